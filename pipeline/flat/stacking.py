"""How many wheels one stacked pass takes: enough to save the per-call cost, few enough to stay in cache."""

from __future__ import annotations

STACKED_SAMPLES = 400_000
"""Samples of one array of a stacked filtering pass (~3.2 MB of float64): an 8-car passage's
preparation measured fastest at 400-600k (against 200k: 10 km/h 115 -> 103 ms, 30 km/h 47 -> 44,
120 km/h 21.6 -> 19.7); 64 wheels at 10 km/h in one stack would make 20-30 MB arrays."""
ELEMENTWISE_SAMPLES = 50_000
"""Samples of one array of a chain of elementwise passes (interpolation): its temporaries stay
in the core's 1 MB L2 (200k measured 25 % slower at 10 km/h, 25k slower at 120 km/h)."""


def cache_sized_chunks(items: list, samples: list[int], limit: int = STACKED_SAMPLES) -> list[list]:
    """Consecutive runs of ``items`` whose ``samples`` add up to at most ``limit`` (at least one item each).

    Parameters
    ----------
    items : list, length n
    samples : list of int, length n
        Samples each item adds to the stacked arrays.
    limit : int

    Returns
    -------
    list of list, the items in order.
    """
    chunks: list[list] = []
    total = limit + 1
    for item, size in zip(items, samples):
        if total + size > limit:
            chunks.append([])
            total = 0
        chunks[-1].append(item)
        total += size
    return chunks

"""Real-time ratio of the simulator: an 8-car EMU passage at 50 km/h, all 66 channels.

Prints simulated seconds per wall-clock second and per CPU second of this process (the
one-core figure, which does not depend on what else the machine is running), once for
healthy wheels and once with the four defective wheels of the thesis's Table 6.1.

    .venv/bin/python bench/sim_speed.py
"""

from __future__ import annotations

import time

from interrogator_sim import Simulator, load_scenario
from interrogator_sim.simulator import SimBlock
from interrogator_sim.thesis import thesis_test1_scenario


def _ratio(scenario) -> tuple[float, float, float, int]:
    """(wall-clock ratio, CPU ratio, setup s, values generated) of one scenario."""
    t0 = time.perf_counter()
    sim = Simulator(scenario)
    t1, cpu1 = time.perf_counter(), time.process_time()
    samples = 0
    for item in sim.stream(block_s=0.01):
        if isinstance(item, SimBlock):
            samples += item.wavelengths_nm.size
    t2, cpu2 = time.perf_counter(), time.process_time()
    simulated = sim.end_time_s()
    return simulated / (t2 - t1), simulated / (cpu2 - cpu1), t1 - t0, samples


def main() -> None:
    healthy = load_scenario({"schema": "trackside.scenario/1", "seed": 1,
                             "trains": [{"consist": "emu8", "speed_kmh": 50}]})
    defective = thesis_test1_scenario(50, run=1)
    for name, scenario in (("healthy emu8 @50 km/h", healthy),
                           ("thesis test I wheels @50 km/h", defective)):
        wall, cpu, setup, samples = _ratio(scenario)
        print(f"{name}: {wall:.1f}x real time by the wall clock, {cpu:.1f}x per CPU second "
              f"({samples} values; setup {setup:.2f} s, FE models cached after the first)")


if __name__ == "__main__":
    main()

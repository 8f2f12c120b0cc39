"""The simulated interrogator on the bus: paces the simulator in real time and publishes
frame batches (about 10 ms each) and each train's ground truth after it has left.

It also plays the site's train describer: every train with a ``train_id`` is announced on
``trackside/<site>/describer`` (``trackside.train_announcement/1``) ``announce_lead_s``
before its leading axle reaches the array, with ``t_expected_s`` on the frames' clock.
"""

from __future__ import annotations

import json
import logging
import threading
import time

from interrogator_sim import SimBlock, Simulator
from interrogator_sim.simulator import TrainApproach
from schemas import frames, keys
from schemas.layout import Layout
from schemas.messages import TrainAnnouncement, dumps
from schemas.truth import PassageTruth
from services.transport import open_session, wait_for_roles

logger = logging.getLogger(__name__)


class SimService:
    def __init__(self, scenario, layout: Layout, connect: list[str], realtime: bool = True,
                 block_s: float = 0.01, wait_for: list[str] | None = None, speed: float = 1.0,
                 announce_lead_s: float = 10.0):
        """``speed``: simulated seconds per wall second when paced (``realtime``); an
        accelerated soak paces above 1 because unpaced output outruns any bounded queue.
        ``announce_lead_s``: how long (simulated s) before its head reaches the array an
        identified train is announced."""
        if not speed > 0:
            raise ValueError(f"speed must be positive, got {speed}")
        if not announce_lead_s > 0:
            raise ValueError(f"announce_lead_s must be positive, got {announce_lead_s}")
        self.announce_lead_s = announce_lead_s
        self.speed = speed
        self.wait_for = wait_for or []
        self.sim = Simulator(scenario, layout)
        self.layout = layout
        self.layout_id = layout.layout_id()
        self.realtime = realtime
        self.block_s = block_s
        self.session = open_session("client", connect=connect)
        self.publishers = {g.name: self.session.declare_publisher(keys.raw(layout.site, g.name))
                           for g in layout.groups}
        self.batches_sent = 0

    def run(self, stop: threading.Event) -> None:
        # A real interrogator streams whether anyone listens; the simulator waits for the
        # services it was told about so that a short scenario is not lost at start-up.
        if not wait_for_roles(self.session, self.layout.site, self.wait_for, stop):
            self.close()
            return
        # Wall-clock origin of the simulator clock: frames carry absolute Unix times.
        start_ns = time.time_ns()
        mono0 = time.monotonic()
        logger.info("simulator streaming site %s (%s)", self.layout.site,
                    f"paced at {self.speed:g}x real time" if self.realtime else "as fast as possible")
        for item in self.sim.stream(block_s=self.block_s, announce_lead_s=self.announce_lead_s):
            if stop.is_set():
                break
            if isinstance(item, SimBlock):
                rate = self.layout.group(item.group).rate_hz
                if self.realtime:
                    due = mono0 + (item.t0_s + item.wavelengths_nm.shape[0] / rate) / self.speed
                    delay = due - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        break
                batch = frames.FrameBatch(
                    site=self.layout.site, group=item.group, first_sample_index=item.first_sample_index,
                    t0_ns=start_ns + round(item.t0_s * 1e9), rate_hz=rate, layout_id=self.layout_id,
                    wavelengths_nm=item.wavelengths_nm)
                self.publishers[item.group].put(frames.encode(batch))
                self.batches_sent += 1
            elif isinstance(item, PassageTruth):
                offset_s = start_ns / 1e9
                pid = keys.passage_id(self.layout.site, offset_s + item.t_first_axle_s)
                self.session.put(keys.truth(self.layout.site, keys.passage_key(pid)), json.dumps(
                    {"clock_offset_s": offset_s, "truth": item.model_dump(by_alias=True, mode="json")}))
                logger.info("train %d (%s, %d axles) has left the array", item.train_index,
                            item.consist, len(item.axles))
            elif isinstance(item, TrainApproach):
                announcement = TrainAnnouncement(site=self.layout.site, t_expected_s=start_ns / 1e9 + item.t_expected_s,
                                                 train=item.train)
                self.session.put(keys.describer(self.layout.site), dumps(announcement))
                logger.info("train %d (%s) announced, expected at the array in %.1f s", item.train_index,
                            item.train["train_id"], item.t_expected_s - item.t_announce_s)
        self.close()

    def close(self) -> None:
        for p in self.publishers.values():
            p.undeclare()
        self.session.close()

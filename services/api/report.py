"""Per-wheel report of one passage: JSON rows, and CSV for maintenance systems."""

from __future__ import annotations

import csv
import io

from schemas.messages import PassageRecord, WheelVerdict
from services.api.models import ReportWheelRow, TrainReport

CSV_COLUMNS = [name for name in ReportWheelRow.model_fields if name != "flat_defects"] + [
    "flat_defect_count", "flat_defects"]


def train_report(passage: PassageRecord, verdicts: list[WheelVerdict], alarms: dict[tuple[int, str], dict],
                 identities: dict[tuple[int, str], tuple[str, int, float]]) -> TrainReport:
    """Rows for every wheel with a verdict, sorted by axle then side; missing wheels named."""
    rows = []
    for v in sorted(verdicts, key=lambda v: (v.axle_index, v.side)):
        alarm = alarms.get((v.axle_index, v.side))
        vehicle, axle_in_vehicle, score = identities.get((v.axle_index, v.side), (None, None, None))
        depths = [d.depth_mm for d in v.flat.defects if d.depth_mm is not None]
        rows.append(ReportWheelRow(
            passage_id=v.passage_id, site=v.site, train_id=passage.train_id, axle_index=v.axle_index,
            side=v.side, rail=v.rail, vehicle=vehicle, axle_in_vehicle=axle_in_vehicle, speed_kmh=v.speed_kmh,
            static_load_kN=v.static_load_kN, peak_dynamic_load_kN=v.peak_dynamic_load_kN,
            dynamic_ratio=v.dynamic_ratio, flat_status=v.flat.status, flat_detected=v.flat.detected,
            flat_defects=[{"t_hit_s": d.t_hit_s, "depth_mm": d.depth_mm, "length_mm": d.length_mm,
                           "impact_kN": d.impact_kN, "kind": d.kind} for d in v.flat.defects],
            flat_max_depth_mm=max(depths) if depths else None, polygon_status=v.polygon.status,
            polygon_detected=v.polygon.detected, polygon_order=v.polygon.order,
            polygon_level_db=v.polygon.level_db, detector_tier=v.alarm,
            alarm=alarm["tier"] if alarm else v.alarm, alarm_state=alarm["state"] if alarm else None,
            damage_score=score, config_version=v.config_version))
    have = {(r.axle_index, r.side) for r in rows}
    missing = [f"{a.index}/{side}" for a in passage.axles for side in ("left", "right")
               if (a.index, side) not in have]
    pending = [f"{r.axle_index}/{r.side}" for r in rows if r.polygon_status == "pending"]
    return TrainReport(passage_id=passage.passage_id, site=passage.site, train_id=passage.train_id,
                       t_start_s=passage.t_start_s, t_end_s=passage.t_end_s, direction=passage.direction,
                       axle_count=passage.axle_count, complete=not missing and not pending,
                       missing_wheels=missing, pending_wheels=pending, degraded=passage.degraded,
                       observations=passage.observations,
                       gratings_not_ok={h.sensor_id: h.status for h in passage.sensor_health if h.status != "ok"},
                       wheels=rows)


def report_csv(report: TrainReport) -> str:
    """One CSV row per wheel; defects as ``depth_mm/length_mm/impact_kN`` joined by ``;``
    (empty where not estimated), so a spreadsheet keeps one wheel per line."""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=CSV_COLUMNS, lineterminator="\r\n")
    writer.writeheader()
    for row in report.wheels:
        d = row.model_dump()
        defects = d.pop("flat_defects")
        d["flat_defect_count"] = len(defects)
        d["flat_defects"] = ";".join("/".join("" if x[k] is None else f"{x[k]:g}"
                                              for k in ("depth_mm", "length_mm", "impact_kN")) for x in defects)
        writer.writerow({k: "" if v is None else v for k, v in d.items()})
    return out.getvalue()

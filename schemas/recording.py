"""MCAP recording layout (`trackside.recording/1`): one file per passage.

| topic            | message encoding        | schema                          | content |
|------------------|-------------------------|---------------------------------|---------|
| ``/raw/<group>`` | ``x-trackside-frames-1``| none (bytes = one or more trackside.frames/1 batches back to back, about 0.1 s) | raw wavelength batches, lossless |
| ``/passage_start`` | json                  | trackside.passage_start/1       | trigger time |
| ``/window``      | json                    | trackside.window/1 header       | per-wheel window index (sample spans) |
| ``/passage``     | json                    | trackside.passage/1             | segmentation result |
| ``/verdict``     | json                    | trackside.verdict/1             | per-wheel verdict |
| ``/evidence``    | json                    | trackside.evidence/1            | per-wheel detector evidence (anomalies, spectra) |
| ``/alarm``       | json                    | trackside.alarm/1               | alarms raised |
| ``/early/verdict`` | json                  | trackside.verdict/1             | per-wheel verdict as published while the train was on the array (polygon pending); its flat part equals the final one |
| ``/early/alarm`` | json                    | trackside.alarm/1               | alarm as first raised from the early verdict |
| ``/strain/<group>`` | json                 | trackside.strain_preview/1      | strain of every grating, microstrain from the quiet track at the file start, averaged to 250 Hz: for plotting in Foxglove (the raw topics keep every sample) |

Metadata records: ``trackside.layout`` (the layout JSON), ``trackside.config`` (detector
configuration and its version, and the train describer's train object), ``trackside.site_state``
(the site's learned detector state the passage was judged with: a replay starts from it),
``trackside.software`` (software version).  Log times are
the data's own time in ns (Unix epoch for live data).
"""

RECORDING_PROFILE = "trackside.recording/1"
RAW_ENCODING = "x-trackside-frames-1"
TOPIC_PASSAGE_START = "/passage_start"
TOPIC_WINDOW = "/window"
TOPIC_PASSAGE = "/passage"
TOPIC_VERDICT = "/verdict"
TOPIC_EVIDENCE = "/evidence"
TOPIC_ALARM = "/alarm"
TOPIC_EARLY_VERDICT = "/early/verdict"
TOPIC_EARLY_ALARM = "/early/alarm"
META_LAYOUT = "trackside.layout"
META_CONFIG = "trackside.config"
META_SOFTWARE = "trackside.software"
META_SITE_STATE = "trackside.site_state"


PREVIEW_MAX_RATE_HZ = 250.0


def raw_topic(group: str) -> str:
    return f"/raw/{group}"


def preview_topic(group: str) -> str:
    return f"/strain/{group}"


def preview_schema(sensor_ids: list[str]) -> dict:
    """JSON Schema (draft 2020-12, ``type: object``, as Foxglove requires) of a preview frame."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "trackside.strain_preview/1",
        "type": "object",
        "properties": {sid: {"type": ["number", "null"], "description": f"{sid}, microstrain"}
                       for sid in sensor_ids},
    }

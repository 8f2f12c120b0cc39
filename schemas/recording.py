"""MCAP recording layout (`trackside.recording/1`): one file per passage.

| topic            | message encoding        | schema                          | content |
|------------------|-------------------------|---------------------------------|---------|
| ``/raw/<group>`` | ``x-trackside-frames-1``| none (bytes = trackside.frames/1 batch) | raw wavelength batches, lossless |
| ``/passage_start`` | json                  | trackside.passage_start/1       | trigger time |
| ``/window``      | json                    | trackside.window/1 header       | per-wheel window index (sample spans) |
| ``/passage``     | json                    | trackside.passage/1             | segmentation result |
| ``/verdict``     | json                    | trackside.verdict/1             | per-wheel verdict |
| ``/evidence``    | json                    | trackside.evidence/1            | per-wheel detector evidence (anomalies, spectra) |
| ``/alarm``       | json                    | trackside.alarm/1               | alarms raised |

Metadata records: ``trackside.layout`` (the layout JSON), ``trackside.config`` (detector
configuration and its version), ``trackside.software`` (software version).  Log times are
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
META_LAYOUT = "trackside.layout"
META_CONFIG = "trackside.config"
META_SOFTWARE = "trackside.software"


def raw_topic(group: str) -> str:
    return f"/raw/{group}"

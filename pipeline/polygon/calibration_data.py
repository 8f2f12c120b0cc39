"""Level calibration table (written by bench/polygon_calibrate.py; do not edit by hand)."""

CALIBRATION = {"version": "uncalibrated", "speeds_kmh": [20.0], "orders": [20], "log10_gain": {}}

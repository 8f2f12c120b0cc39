"""Every wire and file format of Trackside, defined once and versioned."""

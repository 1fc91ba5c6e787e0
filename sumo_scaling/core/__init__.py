"""The shared core of both halves: the network, trip records and their placement on it, GeoJSON,
time of day, SUMO file formats and atomic output files."""

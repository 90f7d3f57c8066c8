"""The Open Source Leg as an acquisition source (issue 24): SDK devices, a 1-D LIDAR driver,
the leg's calibration and its safety off the bench.  Runs in the leg's own environment
(``.venv-osl``: opensourceleg 3.5, numpy < 2); only :mod:`.source` imports the SDK."""

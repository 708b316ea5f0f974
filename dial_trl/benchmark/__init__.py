"""The embedded default benchmark: highway-env scenarios driven by an IDM/MOBIL demonstrator, written as
WOD-E2E-shaped LeRobot datasets (:mod:`dial_trl.benchmark.build`)."""

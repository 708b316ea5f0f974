"""WOD-E2E: TFRecord reading, the record schema subset, conversion to LeRobot datasets, submissions."""

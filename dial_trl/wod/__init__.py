"""WOD-E2E: TFRecord reading, the record schema subset, conversion to LeRobot datasets, submissions."""

from dial_trl.wod.convert import ConvertOptions, ConvertStats, convert_wod_e2e, write_benchmark_meta
from dial_trl.wod.submission import build_submission, format_num_parameters, validate_submission, write_submission
from dial_trl.wod.tfrecord import TFRecordError, iter_records, read_record_at, write_records

__all__ = [
    "ConvertOptions",
    "ConvertStats",
    "TFRecordError",
    "build_submission",
    "convert_wod_e2e",
    "format_num_parameters",
    "iter_records",
    "read_record_at",
    "validate_submission",
    "write_benchmark_meta",
    "write_records",
    "write_submission",
]

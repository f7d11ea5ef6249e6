"""Dataset jobs: each describes its work as shards for :mod:`cordriver.runner` and runs on any executor.

* :mod:`cordriver.jobs.annotate`: corridor annotation of whole datasets into one Parquet file.
"""

from cordriver.jobs.annotate import (
    AnnotationJob,
    AnnotationSummary,
    annotate_to_file,
    parts_dir_for,
    summary_path_for,
)

__all__ = ["AnnotationJob", "AnnotationSummary", "annotate_to_file", "parts_dir_for", "summary_path_for"]

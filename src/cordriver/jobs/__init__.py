"""Dataset jobs: each describes its work as shards for :mod:`cordriver.runner` and runs on any executor.

* :mod:`cordriver.jobs.annotate`: corridor annotation of whole datasets into one Parquet file.
* :mod:`cordriver.jobs.closedloop`: closed-loop evaluation in resumable shards, merged into Parquet (imported on its own:
  it needs the simulator).
"""

from cordriver.jobs.annotate import (
    AnnotationJob,
    AnnotationSummary,
    annotate_to_file,
    parts_dir_for,
    summary_path_for,
)

__all__ = ["AnnotationJob", "AnnotationSummary", "annotate_to_file", "parts_dir_for", "summary_path_for"]

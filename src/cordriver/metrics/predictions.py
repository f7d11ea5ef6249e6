"""The predictions file that ``cordriver eval`` reads and ``cordriver demo`` writes.

Keyed by sample id ``"{scene_id}/{keyframe}"`` (keyframe = position in ``Scene.keyframes``),
everything in the sample's ego frame (x forward, y left, origin at the ego reference point =
rear axle for nuScenes, metres, radians):

* ``.npz``: ``sample_id`` ``(N,)`` str, ``trajectory`` ``(N, 6, 2)`` positions at 0.5 ... 3.0 s,
  optional ``yaw`` ``(N, 6)`` and ``corridor`` ``(N, 6, 5)`` ``[cx, cy, yaw, length, width]``.
* ``.json``: ``{"format": "cordriver.predictions", "version": 1, "predictions": {ID:
  {"trajectory": [[x, y] x 6], "yaw": [6 values] (optional), "corridor": [[5 values] x 6]
  (optional)}}}``; a bare ``{ID: {...}}`` mapping is accepted too.

Optional entries written by ``cordriver predict --mode qp | qp-refined`` (read back, ignored by
the metrics): ``reference`` ``(6, 2)`` (the planner's trajectory before the QP),
``corridor_refined`` ``(6, 5)`` (the CorDriver+ corridor the QP was solved in; ``corridor``
stays the predicted one), ``refine_status`` ``(6,)`` (:class:`cordriver.corridor.RefineStatus`)
and ``qp_status`` (a scalar :class:`cordriver.planning.Status`). A JSON file may carry a
top-level ``"meta"`` object (``mode``, the checkpoint, status counts): :func:`load_predictions_meta`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from cordriver._io import atomic_write_text
from cordriver.errors import SourceReadError
from cordriver.metrics.batch import NUM_STEPS

PREDICTIONS_FORMAT = "cordriver.predictions"
PREDICTIONS_VERSION = 1
ENTRY_SHAPES: dict[str, tuple[int, ...]] = {
    "trajectory": (NUM_STEPS, 2),
    "yaw": (NUM_STEPS,),
    "corridor": (NUM_STEPS, 5),
    "reference": (NUM_STEPS, 2),
    "corridor_refined": (NUM_STEPS, 5),
    "refine_status": (NUM_STEPS,),
    "qp_status": (),
}


def load_predictions(path: str | os.PathLike) -> dict[str, dict[str, np.ndarray]]:
    """Read a predictions file: sample id -> ``{"trajectory": (6, 2), "yaw"?: (6,), "corridor"?: (6, 5)}``.

    Raises:
        SourceReadError: missing or unreadable file, wrong layout or shapes.
    """
    out, bad = load_predictions_checked(path)
    if bad:
        sid, reason = next(iter(bad.items()))
        raise SourceReadError(path, f"sample {sid}: {reason}")
    return out


def load_predictions_checked(
    path: str | os.PathLike,
) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, str]]:
    """Like :func:`load_predictions`, but an entry with a wrong shape or unreadable values is
    returned apart instead of failing the file (``cordriver eval`` scores it as a failed sample).

    Returns:
        ``(predictions, bad)``: the well-formed entries, and sample id -> reason for the others.

    Raises:
        SourceReadError: missing or unreadable file, wrong layout.
    """
    path = Path(path)
    if not path.is_file():
        raise SourceReadError(path, "file not found")
    out: dict[str, dict[str, np.ndarray]] = {}
    bad: dict[str, str] = {}
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "sample_id" not in z.files or "trajectory" not in z.files:
                    raise SourceReadError(
                        path, f"expected arrays sample_id and trajectory, found {sorted(z.files)}"
                    )
                ids = [str(s) for s in z["sample_id"]]
                arrays = {k: z[k] for k in ENTRY_SHAPES if k in z.files}
            for k, a in arrays.items():
                if len(a) != len(ids):
                    raise SourceReadError(path, f"{k} has {len(a)} rows for {len(ids)} sample ids")
            for i, sid in enumerate(ids):
                out[sid] = {k: np.asarray(a[i], np.float64) for k, a in arrays.items()}
        else:
            data = json.loads(path.read_text())
            if isinstance(data, dict) and "predictions" in data:
                if data.get("format", PREDICTIONS_FORMAT) != PREDICTIONS_FORMAT:
                    raise SourceReadError(
                        path, f"format {data.get('format')!r}, expected {PREDICTIONS_FORMAT!r}"
                    )
                data = data["predictions"]
            if not isinstance(data, dict):
                raise SourceReadError(path, "expected a mapping of sample id -> prediction")
            if data and not any(isinstance(e, dict) and "trajectory" in e for e in data.values()):
                raise SourceReadError(path, "no entry has a 'trajectory': not a predictions file")
            for sid, entry in data.items():
                if not isinstance(entry, dict) or "trajectory" not in entry:
                    bad[str(sid)] = "expected an object with 'trajectory'"
                    continue
                try:
                    out[str(sid)] = {
                        k: np.asarray(entry[k], np.float64) for k in ENTRY_SHAPES if entry.get(k) is not None
                    }
                except (TypeError, ValueError) as exc:
                    bad[str(sid)] = f"values are not numbers ({exc})"
    except (OSError, ValueError) as exc:
        if isinstance(exc, SourceReadError):
            raise
        raise SourceReadError(path, f"cannot read predictions ({exc})") from None
    for sid, entry in list(out.items()):
        for k, a in entry.items():
            if a.shape != ENTRY_SHAPES[k]:
                bad[sid] = f"{k} has shape {a.shape}, expected {ENTRY_SHAPES[k]}"
                del out[sid]
                break
    return out, bad


def load_predictions_meta(path: str | os.PathLike) -> dict:
    """The top-level ``"meta"`` object of a JSON predictions file (``{}`` when absent or for ``.npz``).

    Raises:
        SourceReadError: missing or unreadable file.
    """
    path = Path(path)
    if not path.is_file():
        raise SourceReadError(path, "file not found")
    if path.suffix == ".npz":
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SourceReadError(path, f"cannot read predictions ({exc})") from None
    meta = data.get("meta", {}) if isinstance(data, dict) and "predictions" in data else {}
    return dict(meta) if isinstance(meta, dict) else {}


def save_predictions(
    path: str | os.PathLike, predictions: dict[str, dict[str, np.ndarray]], meta: dict | None = None
) -> None:
    """Write predictions in the JSON format :func:`load_predictions` reads (``meta``: a JSON-able dict),
    atomically (a temporary file in the same folder, renamed)."""
    body = {sid: {k: np.asarray(v).tolist() for k, v in entry.items()} for sid, entry in predictions.items()}
    doc = {"format": PREDICTIONS_FORMAT, "version": PREDICTIONS_VERSION, "predictions": body}
    if meta:
        doc["meta"] = meta
    atomic_write_text(path, json.dumps(doc))


__all__ = [
    "ENTRY_SHAPES",
    "PREDICTIONS_FORMAT",
    "PREDICTIONS_VERSION",
    "load_predictions",
    "load_predictions_checked",
    "load_predictions_meta",
    "save_predictions",
]

"""The paper's tables as experiments: train what a table needs, predict, evaluate, tabulate.

* **Table 1** (comparison): constant velocity, the ego-status MLP, ``M0``, CorDriver (``M2`` +
  stage 2 ``T3-1``, mode ``qp``) and CorDriver+ (the same model, mode ``qp-refined``).
* **Table 2** (ablation): ``M0``, ``M1`` (+ ``L_cor``), ``M2`` (+ auxiliary losses) in mode
  ``reference``, and ``M3`` = ``M2`` + stage 2 (``T3-1``) in mode ``qp``.
* **Table 3** (optimization learning): the 8 detach settings ``T3-0`` ... ``T3-7`` of stage 2
  from the same ``M2`` checkpoint, mode ``qp``, with the per-step ``L_imi`` gradient norms
  (mean and variance over the last epoch) that the paper uses to explain the table.

The data is split at scene level (seeded) into train / val / test; every row is evaluated on
the test scenes under each protocol (``cordriver``, the paper's numbers, and ``exact``) with
bootstrap intervals over samples. Runs live in ``OUTPUT/runs/<name>-<hash>`` keyed by the
budget, the configs and the data identity, so a second table reuses the checkpoints of the
first (and the feature cache in ``OUTPUT/cache``). Library code: no printing, no plots; the
CLI (``cordriver experiment``) writes the markdown, the JSON and the figures.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cordriver.errors import InputError

logger = logging.getLogger(__name__)

TABLES = ("table1", "table2", "table3")


@dataclass(frozen=True)
class ExperimentBudget:
    """How much an experiment trains and how it evaluates.

    Attributes:
        size: planner preset (``tiny``, ``cpu``, ``gpu``). features: feature preset (``tiny``, ``default``).
        max_epochs: stage-1 epochs. stage2_epochs: stage-2 epochs.
        batch_size: samples per step. limit_train_batches: cap on steps per epoch (None: all).
        lr: stage-1 learning rate (None: the preset's, 1e-3).
        stage2_fallback: :attr:`~cordriver.training.stage2.Stage2Config.fallback` of the stage-2
            runs (``reference``: the paper's training rule; ``slack``: slack solutions are imitated; the
            earlier names ``not_solved`` / ``failed`` are read as these).
        qp_gradient: :attr:`~cordriver.training.stage2.Stage2Config.qp_gradient` of the stage-2
            run of Tables 1 and 2 (``hard``: the paper; ``smooth``: the log-barrier QP). Table 3
            always has the 8 hard rows and the smoothed rows ``1s``, ``7s``.
        smooth_mu: barrier weight of the smoothed runs.
        val_fraction, test_fraction: scene-level split fractions; split_seed its seed.
        seed: training seed. num_bootstrap: bootstrap resamples of the intervals.
        protocols: metric protocols (``cordriver`` first: the paper's numbers).
        accelerator: Lightning accelerator of the training runs.
    """

    size: str = "cpu"
    features: str = "default"
    max_epochs: int = 20
    stage2_epochs: int = 4
    batch_size: int = 64
    limit_train_batches: int | None = None
    lr: float | None = None
    stage2_fallback: str = "reference"
    qp_gradient: str = "hard"
    smooth_mu: float = 1e-2
    val_fraction: float = 0.15
    test_fraction: float = 0.25
    split_seed: int = 0
    seed: int = 0
    num_bootstrap: int = 1000
    protocols: tuple[str, ...] = ("cordriver", "exact")
    accelerator: str = "cpu"

    def __post_init__(self) -> None:
        if self.max_epochs < 1 or self.stage2_epochs < 1 or self.batch_size < 1:
            raise InputError("ExperimentBudget: max_epochs, stage2_epochs and batch_size must be >= 1")
        if not (0 < self.test_fraction < 1 and 0 <= self.val_fraction < 1 - self.test_fraction):
            raise InputError(
                f"ExperimentBudget: need 0 < test_fraction < 1 and 0 <= val_fraction < 1 - test_fraction, got "
                f"{self.test_fraction}, {self.val_fraction}"
            )
        if self.qp_gradient not in ("hard", "smooth"):
            raise InputError(
                f"ExperimentBudget.qp_gradient must be 'hard' or 'smooth', got {self.qp_gradient!r}"
            )
        if not self.smooth_mu > 0:
            raise InputError(f"ExperimentBudget.smooth_mu must be > 0, got {self.smooth_mu!r}")
        object.__setattr__(self, "protocols", tuple(self.protocols))
        from cordriver.planning.policy import fallback_name

        try:
            object.__setattr__(self, "stage2_fallback", fallback_name(self.stage2_fallback))
        except InputError as exc:
            raise InputError(f"ExperimentBudget.stage2_{exc}") from None


BUDGET_QUICK = ExperimentBudget(
    size="tiny", features="tiny", max_epochs=12, stage2_epochs=2, batch_size=32, lr=3e-3, num_bootstrap=200
)
"""A few minutes on 2 cores: tiny model and features, 12 + 2 epochs (CI; the numbers show the pipeline runs)."""

BUDGET_DEFAULT = ExperimentBudget()
"""The CPU-default planner, 20 + 4 epochs."""


@dataclass
class Row:
    """One row of a table.

    Attributes:
        key: short id (``M0``, ``T3-1``, ``cv``...). label: the row's name in the paper's layout.
        description: what the row is. mode: inference mode. checkpoint: the model ("" for a baseline).
        summaries: protocol -> :meth:`cordriver.metrics.MetricSummary.to_dict`. groups: the same
            per kind of test scene (``synthetic``, ``real``) when the test set has both.
        qp_status: QP status counts (qp modes). qp_source: which trajectory the QP policy kept
            (``reference`` / ``qp`` / ``slack`` counts, qp modes). fallback: the QP policy's fallback
            (``reference``, the paper, or ``slack``; qp modes). extra: anything else (detach flags,
            gradient stats).
    """

    key: str
    label: str
    description: str
    mode: str = "reference"
    checkpoint: str = ""
    summaries: dict = field(default_factory=dict)
    groups: dict = field(default_factory=dict)
    qp_status: dict = field(default_factory=dict)
    qp_source: dict = field(default_factory=dict)
    fallback: str = ""
    extra: dict = field(default_factory=dict)


@dataclass
class TableResult:
    """A finished table: rows, the split, the budget, the data, timing."""

    name: str
    rows: list[Row]
    data: list[str]
    split: dict
    budget: dict
    num_test_samples: int
    wall_s: float
    predictions: dict = field(default_factory=dict)  # row key -> predictions (for figures)
    grad_history: dict = field(default_factory=dict)  # stage-2 run -> per-step gradient norms
    split_given: bool = False  # the test (and validation) scenes were given, not split off

    def to_dict(self) -> dict:
        return {
            "table": self.name,
            "data": self.data,
            "split": self.split,
            "budget": self.budget,
            "num_test_samples": self.num_test_samples,
            "wall_s": self.wall_s,
            "rows": [dataclasses.asdict(r) for r in self.rows],
            "grad_history": self.grad_history,
            "split_given": self.split_given,
        }


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


# budget fields that only stage 2 reads: a stage-1 run's key leaves them out, so stage-2 variants share it
STAGE2_BUDGET_FIELDS = ("stage2_epochs", "stage2_fallback", "qp_gradient", "smooth_mu")


class Experiment:
    """Shared state of one ``cordriver experiment`` call: the data split, caches, runs.

    Args:
        scenes: the loaded scenes (any source).
        output_dir: where runs, caches and reports go.
        budget: :class:`ExperimentBudget`.
        data_label: the inputs as given (for the report).
        progress: called with a one-line message at each stage (the CLI prints it).
        val_scenes, test_scenes: explicit validation / test scenes; with ``test_scenes``
            ``scenes`` are all training scenes (no seeded split).
        stage1_checkpoints: preset -> an existing stage-1 checkpoint to use instead of
            training that preset (it must have been trained on the training scenes).
    """

    def __init__(
        self,
        scenes: Sequence,
        output_dir: str | Path,
        budget: ExperimentBudget = BUDGET_DEFAULT,
        data_label: Sequence[str] = (),
        progress: Callable[[str], None] | None = None,
        val_scenes: Sequence = (),
        test_scenes: Sequence = (),
        stage1_checkpoints: dict[str, str] | None = None,
    ) -> None:
        from cordriver.model.config import FEATURE_PRESETS
        from cordriver.model.data import scene_fingerprint, split_scenes

        if len(scenes) + len(test_scenes) < 2:
            raise InputError(f"an experiment needs at least 2 scenes (train and test), got {len(scenes)}")
        if budget.features not in FEATURE_PRESETS:
            raise InputError(f"unknown feature preset {budget.features!r}; known: {sorted(FEATURE_PRESETS)}")
        self.budget = budget
        self.out = Path(output_dir)
        self.data_label = list(data_label)
        self.progress = progress or (lambda msg: logger.info("%s", msg))
        self.feature_config = FEATURE_PRESETS[budget.features]
        self.stage1_checkpoints = dict(stage1_checkpoints or {})
        for preset, path in self.stage1_checkpoints.items():
            if not Path(path).is_file():
                raise InputError(f"stage-1 checkpoint for {preset} not found: {path}")
        by_id = {s.scene_id: s for s in [*scenes, *val_scenes, *test_scenes]}
        if test_scenes:
            split = {
                "train": [s.scene_id for s in scenes],
                "val": [s.scene_id for s in val_scenes],
                "test": [s.scene_id for s in test_scenes],
            }
            ids = [i for part in split.values() for i in part]
            if len(set(ids)) != len(ids):
                raise InputError("the training, validation and test scenes overlap")
        else:
            fractions = (
                1 - budget.val_fraction - budget.test_fraction,
                budget.val_fraction,
                budget.test_fraction,
            )
            if budget.val_fraction == 0 or len(by_id) < 3:
                fractions = (1 - budget.test_fraction, 0.0, budget.test_fraction)
            split = split_scenes(sorted(by_id), fractions, budget.split_seed)
        self.split = {k: sorted(v) for k, v in split.items()}
        self.split_given = bool(test_scenes)
        if not self.split["train"] or not self.split["test"]:
            raise InputError(f"the scene split left no training or no test scene: {self.split}")
        self.train_scenes = [by_id[i] for i in self.split["train"]]
        self.val_scenes = [by_id[i] for i in self.split.get("val", [])]
        self.test_scenes = [by_id[i] for i in self.split["test"]]
        self.data_id = _hash(sorted(scene_fingerprint(s) for s in by_id.values()))
        self._samples = None

    # -- runs ------------------------------------------------------------------------------
    def _datamodule(self, command_balance: float = 0.0):
        from cordriver.model.data import CorridorSource
        from cordriver.training import PlannerDataModule

        b = self.budget
        return PlannerDataModule(
            self.train_scenes,
            self.out / "cache",
            self.feature_config,
            CorridorSource("compute"),
            val_data=self.val_scenes or None,
            batch_size=b.batch_size,
            seed=b.seed,
            command_balance=command_balance,
        )

    def _run_dir(self, name: str, spec: dict, stage: int) -> Path:
        budget = dataclasses.asdict(self.budget)
        if stage == 1:
            budget = {k: v for k, v in budget.items() if k not in STAGE2_BUDGET_FIELDS}
        from cordriver import __version__

        key = _hash(
            {
                "spec": spec,
                "data": self.data_id,
                "split": self.split,
                "budget": budget,
                "version": __version__,
            }
        )
        return self.out / "runs" / f"{name}-{key}"

    def _reuse_or_fit(self, label: str, run: Path, epochs: int, make_module: Callable) -> str:
        """The checkpoint of ``run`` if it finished before, else train ``make_module()`` into it."""
        import torch

        from cordriver.training import Stage2Module, fit_stage1

        done = run / "done.json"
        if done.is_file():
            self.progress(f"reuse {label}: {run}")
            return json.loads(done.read_text())["checkpoint"]
        self.progress(f"train {label} ({epochs} epochs) -> {run}")
        module = make_module()
        balance = module.train_config.command_balance  # TrainConfig.command_balance (stage 2: its stage 1's)
        with torch.random.fork_rng(devices=[]):
            result = fit_stage1(
                module,
                self._datamodule(balance),
                run,
                max_epochs=epochs,
                accelerator=self.budget.accelerator,
                limit_train_batches=self.budget.limit_train_batches,
                enable_progress_bar=False,
            )
        if isinstance(module, Stage2Module):
            (run / "grad_history.json").write_text(json.dumps(module.grad_history))
        ckpt = result.last_checkpoint
        done.write_text(json.dumps({"checkpoint": ckpt, "metrics": result.metrics, "wall_s": result.wall_s}))
        return ckpt

    def stage1(self, preset: str) -> str:
        """Checkpoint of a stage-1 preset (``M0``, ``M1``, ``M2``, ``ego-mlp``), trained unless done."""
        from cordriver.model.config import PLANNER_PRESETS, TRAIN_PRESETS, EgoMLPConfig
        from cordriver.training import Stage1Module

        b = self.budget
        if preset in self.stage1_checkpoints:
            self.progress(f"use the given {preset} checkpoint: {self.stage1_checkpoints[preset]}")
            return self.stage1_checkpoints[preset]
        if preset == "ego-mlp":
            train = dataclasses.replace(TRAIN_PRESETS["M0"], name="ego-mlp", model="ego_mlp")
            model = EgoMLPConfig()
        else:
            if preset not in TRAIN_PRESETS:
                raise InputError(f"unknown stage-1 preset {preset!r}")
            train = TRAIN_PRESETS[preset]
            if b.size not in PLANNER_PRESETS:
                raise InputError(f"unknown planner size {b.size!r}; known: {sorted(PLANNER_PRESETS)}")
            model = PLANNER_PRESETS[b.size]
        train = dataclasses.replace(train, seed=b.seed, batch_size=b.batch_size, max_epochs=b.max_epochs)
        if b.lr is not None:
            train = dataclasses.replace(train, lr=b.lr)
        spec = {"train": train.to_dict(), "model": model.to_dict(), "features": self.feature_config.to_dict()}
        return self._reuse_or_fit(
            preset,
            self._run_dir(preset, spec, stage=1),
            b.max_epochs,
            lambda: Stage1Module.create(train, model, self.feature_config),
        )

    def stage2(self, preset: str, stage1_preset: str = "M2", qp_gradient: str | None = None) -> str:
        """Checkpoint of stage 2 from a stage-1 preset.

        ``preset`` is a :data:`~cordriver.training.stage2.TABLE3_PRESETS` or
        :data:`~cordriver.training.stage2.TABLE3_SMOOTH_PRESETS` name; ``qp_gradient`` (default:
        the preset's) overrides its gradient option.
        """
        from cordriver.training import TABLE3_PRESETS, TABLE3_SMOOTH_PRESETS, Stage2Module, load_stage1

        b = self.budget
        presets = {**TABLE3_PRESETS, **TABLE3_SMOOTH_PRESETS}
        if preset not in presets:
            raise InputError(f"unknown stage-2 preset {preset!r}; known: {sorted(presets)}")
        base = self.stage1(stage1_preset)
        config = dataclasses.replace(
            presets[preset],
            max_epochs=b.stage2_epochs,
            seed=b.seed,
            fallback=b.stage2_fallback,
            qp_gradient=qp_gradient or presets[preset].qp_gradient,
            smooth_mu=b.smooth_mu,
        )
        return self._reuse_or_fit(
            f"{stage1_preset} + stage 2 {preset} ({config.qp_gradient} gradient)",
            self._run_dir(f"{stage1_preset}+{preset}", {"stage2": config.to_dict(), "base": base}, stage=2),
            b.stage2_epochs,
            lambda: Stage2Module.from_stage1(load_stage1(base), config),
        )

    def grad_history(self, checkpoint: str) -> list[dict]:
        path = Path(checkpoint).parent.parent / "grad_history.json"
        return json.loads(path.read_text()) if path.is_file() else []

    # -- evaluation ------------------------------------------------------------------------
    @property
    def test_samples(self) -> list:
        from cordriver.scene import iter_samples

        if self._samples is None:
            self._samples = [s for scene in self.test_scenes for s in iter_samples(scene)]
        return self._samples

    def predict(self, checkpoint: str, mode: str, fallback: str = "reference") -> dict:
        """Predictions of a checkpoint on the test scenes in an inference mode (QP ``fallback``)."""
        from cordriver.planning import OFFICIAL, CorridorQP
        from cordriver.training import Stage2Module, load_planner_checkpoint, predict_scenes

        module = load_planner_checkpoint(checkpoint)
        layer = None
        if mode != "reference":
            layer = module.qp if isinstance(module, Stage2Module) else CorridorQP(OFFICIAL)
        return predict_scenes(
            module.model, self.test_scenes, module.feature_config, mode=mode, layer=layer, fallback=fallback
        )

    def baseline(self, name: str) -> dict:
        from cordriver.metrics.baselines import baseline_prediction

        out = {}
        for s in self.test_samples:
            xy, yaw = baseline_prediction(s, name)
            out[s.sample_id] = {"trajectory": xy, "yaw": yaw}
        return out

    def test_groups(self) -> dict[str, list]:
        """The test samples by the kind of their scene, ``synthetic`` and ``real`` (every other
        source), when the test set has both kinds; else empty (the whole set is the table)."""
        source = {scene.scene_id: scene.source for scene in self.test_scenes}
        groups: dict[str, list] = {"synthetic": [], "real": []}
        for s in self.test_samples:
            groups["synthetic" if source.get(s.scene_id) == "synthetic" else "real"].append(s)
        return groups if all(groups.values()) else {}

    def evaluate(self, preds: dict, samples: list | None = None) -> dict:
        """protocol -> summary dict (values, intervals, counts) on the test samples (or ``samples``)."""
        from cordriver.metrics import NUM_STEPS, OpenLoopBatch, evaluate, summarize
        from cordriver.metrics.protocols import get_protocol

        samples = self.test_samples if samples is None else samples
        xy = np.full((len(samples), NUM_STEPS, 2), np.nan)
        yaw = np.full((len(samples), NUM_STEPS), np.nan)
        for i, s in enumerate(samples):
            if s.sample_id in preds:
                xy[i] = preds[s.sample_id]["trajectory"]
                yaw[i] = preds[s.sample_id].get("yaw", np.full(NUM_STEPS, np.nan))
        batch = OpenLoopBatch.from_samples(samples, xy, yaw)
        out = {}
        for name in self.budget.protocols:
            r = evaluate(batch, get_protocol(name))
            out[name] = summarize(r, num_bootstrap=self.budget.num_bootstrap, seed=self.budget.seed).to_dict()
        return out

    def row(
        self,
        key: str,
        label: str,
        description: str,
        preds: dict,
        mode: str = "reference",
        fallback: str = "reference",
        **kw,
    ) -> Row:
        from cordriver.planning import Status
        from cordriver.planning.policy import TrajectorySource

        qp, sources = {}, {}
        if mode != "reference":
            st = np.array([int(p["qp_status"]) for p in preds.values()], np.int64)
            qp = {s.name.lower(): int((st == s).sum()) for s in Status}
            src = np.array([int(p["qp_source"]) for p in preds.values()], np.int64)
            sources = {s.name.lower(): int((src == s).sum()) for s in TrajectorySource}
        self.progress(f"evaluate {key} ({mode}) on {len(self.test_samples)} test samples")
        return Row(
            key,
            label,
            description,
            mode,
            summaries=self.evaluate(preds),
            groups={name: self.evaluate(preds, part) for name, part in self.test_groups().items()},
            qp_status=qp,
            qp_source=sources,
            fallback=fallback if mode != "reference" else "",
            **kw,
        )


def _grad_stats(history: list[dict]) -> dict:
    """Mean, variance and coefficient of variation of each gradient norm over the last epoch."""
    if not history:
        return {}
    last = max(r["epoch"] for r in history)
    rows = [r for r in history if r["epoch"] == last]
    out = {}
    for name in ("weights", "corridor", "trajectory"):
        v = np.array([r[name] for r in rows], np.float64)
        mean = float(v.mean())
        out[name] = {
            "mean": mean,
            "var": float(v.var()),
            "cv": float(v.std() / mean) if mean > 0 else float("nan"),
        }
    return out


def _train_qp_counts(history: list[dict]) -> dict:
    """Fractions of the last stage-2 epoch's training samples the hard QP solved / needed slack for /
    that fell back to the reference (``L_imi`` used the reference), from the gradient history."""
    if not history or "qp_solved" not in history[0]:
        return {}
    last = max(r["epoch"] for r in history)
    rows = [r for r in history if r["epoch"] == last]
    sums = {k: sum(r[f"qp_{k}"] for r in rows) for k in ("solved", "slack", "failed", "fallback")}
    total = sums["solved"] + sums["slack"] + sums["failed"]
    return {k: v / total for k, v in sums.items()} if total else {}


def table_num_rows(name: str) -> int:
    """How many rows :func:`run_table` evaluates for table ``name`` (a progress bar's total)."""
    if name == "table1":
        return 6  # cv, ego MLP, M0, CorDriver, CorDriver+, CorDriver (slack)
    if name == "table2":
        return 5  # M0, M1, M2, M3, M3 (slack)
    from cordriver.training import TABLE3_PRESETS, TABLE3_SMOOTH_PRESETS

    return len(TABLE3_PRESETS) + len(TABLE3_SMOOTH_PRESETS)


def run_table(name: str, experiment: Experiment) -> TableResult:
    """Train what table ``name`` needs, predict and evaluate every row (see the module docstring)."""
    if name not in TABLES:
        raise InputError(f"unknown table {name!r}; choose from {', '.join(TABLES)}")
    t0 = time.perf_counter()
    ex = experiment
    rows: list[Row] = []
    preds_by_row: dict = {}
    grads: dict = {}

    def add(key, label, description, preds, mode="reference", **kw):
        preds_by_row[key] = preds
        rows.append(ex.row(key, label, description, preds, mode, **kw))

    slack_note = "; slack fallback: samples the hard QP does not solve keep the slack solution"

    if name == "table1":
        add("cv", "Constant velocity", "logged speed along the heading", ex.baseline("constant-velocity"))
        ck = ex.stage1("ego-mlp")
        add("ego-mlp", "Ego-status MLP", "AD-MLP style, no scene", ex.predict(ck, "reference"), checkpoint=ck)
        ck = ex.stage1("M0")
        add("M0", "M0", "base planner (reference trajectory)", ex.predict(ck, "reference"), checkpoint=ck)
        ck = ex.stage2("T3-1", qp_gradient=ex.budget.qp_gradient)
        add(
            "cordriver",
            "CorDriver",
            "M2 + stage 2, QP in the predicted corridor",
            ex.predict(ck, "qp"),
            "qp",
            checkpoint=ck,
        )
        add(
            "cordriver+",
            "CorDriver+",
            "as CorDriver, corridor refined by the MER against predicted agents and curbs",
            ex.predict(ck, "qp-refined"),
            "qp-refined",
            checkpoint=ck,
        )
        add(
            "cordriver-slack",
            "CorDriver (slack)",
            "as CorDriver" + slack_note,
            ex.predict(ck, "qp", fallback="slack"),
            "qp",
            fallback="slack",
            checkpoint=ck,
        )
    elif name == "table2":
        for key, label, desc in (
            ("M0", "M0", "Base"),
            ("M1", "M1", "M0 + L_cor"),
            ("M2", "M2", "M1 + Aux Loss"),
        ):
            ck = ex.stage1(key)
            add(key, label, desc, ex.predict(ck, "reference"), checkpoint=ck)
        ck = ex.stage2("T3-1", qp_gradient=ex.budget.qp_gradient)
        smooth = " smooth gradient" if ex.budget.qp_gradient == "smooth" else ""
        add("M3", "M3", f"M2 + Opt (stage 2 T3-1{smooth}, QP)", ex.predict(ck, "qp"), "qp", checkpoint=ck)
        add(
            "M3-slack",
            "M3 (slack)",
            f"M2 + Opt (stage 2 T3-1{smooth}, QP){slack_note}",
            ex.predict(ck, "qp", fallback="slack"),
            "qp",
            fallback="slack",
            checkpoint=ck,
        )
    else:
        from cordriver.training import TABLE3_PRESETS, TABLE3_SMOOTH_PRESETS

        for key, config in {**TABLE3_PRESETS, **TABLE3_SMOOTH_PRESETS}.items():
            ck = ex.stage2(key)
            history = ex.grad_history(ck)
            grads[key] = history
            gradient = "hard" if config.qp_gradient == "hard" else f"smooth (mu {ex.budget.smooth_mu:g})"
            add(
                key,
                key.split("-")[1],
                "learnable: "
                + (", ".join(k for k, v in config.learnable.items() if v) or "none")
                + f"; {gradient} gradient",
                ex.predict(ck, "qp"),
                "qp",
                checkpoint=ck,
                extra={
                    "learnable": config.learnable,
                    "qp_gradient": gradient,
                    "grad": _grad_stats(history),
                    "train_qp": _train_qp_counts(history),
                },
            )
    return TableResult(
        name=name,
        rows=rows,
        data=ex.data_label,
        split=ex.split,
        budget=dataclasses.asdict(ex.budget),
        num_test_samples=len(ex.test_samples),
        wall_s=time.perf_counter() - t0,
        predictions=preds_by_row,
        grad_history=grads,
        split_given=ex.split_given,
    )


# --------------------------------------------------------------------------------------------
# Markdown in the paper's layouts
# --------------------------------------------------------------------------------------------


def _cell(summary: dict, metric: str, col: str, digits: int) -> str:
    v = summary["values"][metric][col]
    return "-" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def _avg_cell(summary: dict, metric: str, digits: int, base: dict | None) -> str:
    v = summary["values"][metric]["avg"]
    lo, hi = summary["ci_low"][metric]["avg"], summary["ci_high"][metric]["avg"]
    if v is None or not np.isfinite(v):
        return "-"
    text = f"{v:.{digits}f}"
    if base is not None:
        b = base["values"][metric]["avg"]
        if b is not None and np.isfinite(b) and b > 0:
            change = 100 * (v - b) / b
            text += f" ({'↓' if change <= 0 else '↑'}{abs(change):.1f}%)"
    if lo is not None and hi is not None and np.isfinite(lo) and np.isfinite(hi):
        text += f" [{lo:.{digits}f}, {hi:.{digits}f}]"
    return text


def table_markdown(result: TableResult, protocol: str) -> str:
    """The table of one protocol in the paper's layout, Avg. with its 95 % bootstrap interval."""
    first = ["ID", "Method"] if result.name == "table1" else ["Model", "Description"]
    if result.name == "table3":
        first = ["ID", "weight", "corridor", "trajectory"]
    cols = ("1s", "2s", "3s")
    head = first + [f"{m} {c}" for m in ("L2 (m)", "ACR (%)", "CCR (%)") for c in (*cols, "Avg.")]
    if result.name == "table3":
        head += [
            "QP gradient",
            "train QPs solved / slack / fallback",
            "‖g‖ weights mean / var (cv)",
            "‖g‖ corridor mean / var (cv)",
            "‖g‖ trajectory mean / var (cv)",
        ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    base = result.rows[0].summaries.get(protocol) if result.name == "table2" else None
    for i, row in enumerate(result.rows):
        s = row.summaries[protocol]
        if result.name == "table1":
            cells = [str(i), row.label]
        elif result.name == "table2":
            cells = [row.label, row.description]
        else:
            lr = row.extra["learnable"]
            cells = [row.label] + ["✓" if lr[k] else "" for k in ("weights", "corridor", "trajectory")]
        for metric, digits in (("l2", 3), ("acr", 2), ("ccr", 2)):
            cells += [_cell(s, metric, c, digits) for c in cols]
            cells.append(_avg_cell(s, metric, digits, base if i > 0 else None))
        if result.name == "table3":
            g = row.extra.get("grad", {})
            tq = row.extra.get("train_qp", {})
            cells.append(row.extra.get("qp_gradient", "hard"))
            cells.append(
                " / ".join(f"{100 * tq[k]:.0f} %" for k in ("solved", "slack", "fallback")) if tq else "-"
            )
            cells += [
                f"{g[k]['mean']:.3g} / {g[k]['var']:.2g} ({g[k]['cv']:.2f})" if k in g else "-"
                for k in ("weights", "corridor", "trajectory")
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report_markdown(result: TableResult) -> str:
    """The whole report: a header (data, split, budget), one table per protocol, QP statuses."""
    b = result.budget
    title = {
        "table1": "Table 1: comparison",
        "table2": "Table 2: ablation",
        "table3": "Table 3: optimization learning",
    }
    out = [
        f"## {title[result.name]}",
        "",
        f"Data: {', '.join(result.data) or '(scenes given in memory)'}; "
        + ("given split: " if result.split_given else f"scene-level split (seed {b['split_seed']}): ")
        + f"{len(result.split['train'])} train / {len(result.split.get('val', []))} val / {len(result.split['test'])} "
        f"test scenes, {result.num_test_samples} test samples. Budget: planner `{b['size']}`, features "
        f"`{b['features']}`, stage 1 {b['max_epochs']} epochs, stage 2 {b['stage2_epochs']} epochs (fallback "
        f"`{b['stage2_fallback']}`, QP gradient `{b.get('qp_gradient', 'hard')}`), batch "
        f"{b['batch_size']}, seed {b['seed']}; {result.wall_s:.0f} s. Avg. with its 95 % bootstrap interval "
        f"({b['num_bootstrap']} resamples).",
    ]
    for protocol in b["protocols"]:
        out += ["", f"Protocol `{protocol}`:", "", table_markdown(result, protocol)]
        for g in result.rows[0].groups if all(r.groups for r in result.rows) else ():
            part = dataclasses.replace(
                result, rows=[dataclasses.replace(r, summaries=r.groups[g]) for r in result.rows]
            )
            n = result.rows[0].groups[g][protocol]["num_samples"]
            out += [
                "",
                f"Protocol `{protocol}`, the {n} test samples of {g} scenes:",
                "",
                table_markdown(part, protocol),
            ]
    qp_rows = [r for r in result.rows if r.qp_status]
    if qp_rows:
        out += [
            "",
            "QP statuses on the test samples: "
            + "; ".join(
                f"{r.key}: " + ", ".join(f"{k} {v}" for k, v in r.qp_status.items() if v) for r in qp_rows
            ),
            "",
            "Trajectory kept per sample (QP policy, fallback in brackets): "
            + "; ".join(
                f"{r.key} [{r.fallback or 'reference'}]: "
                + ", ".join(f"{k} {v}" for k, v in r.qp_source.items() if v)
                for r in qp_rows
            ),
        ]
    return "\n".join(out) + "\n"


def seeds_markdown(results: Sequence[TableResult], protocol: str, group: str | None = None) -> str:
    """One protocol's table over several training seeds: per row and metric the mean of the
    seeds' Avg. values ``± sd`` over the seeds, and in brackets the widest per-seed 95 %
    bootstrap interval over samples (lowest low, highest high); on the test samples of one
    ``group`` (:attr:`Row.groups`) if given."""
    if not results:
        raise InputError("seeds_markdown: no results")
    keys = [r.key for r in results[0].rows]
    head = ["Row", "fallback"] + [f"{m} Avg." for m in ("L2 (m)", "ACR (%)", "CCR (%)")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key in keys:
        rows = [next(r for r in res.rows if r.key == key) for res in results]
        cells = [rows[0].label, rows[0].fallback or "-"]
        sums = [r.summaries[protocol] if group is None else r.groups[group][protocol] for r in rows]
        for metric, digits in (("l2", 3), ("acr", 2), ("ccr", 2)):
            vals = np.array([s["values"][metric]["avg"] for s in sums], np.float64)
            lo = [s["ci_low"][metric]["avg"] for s in sums]
            hi = [s["ci_high"][metric]["avg"] for s in sums]
            if not np.isfinite(vals).any():
                cells.append("-")
                continue
            sd = float(np.nanstd(vals, ddof=1)) if np.isfinite(vals).sum() > 1 else float("nan")
            text = f"{np.nanmean(vals):.{digits}f} ± {sd:.{digits}f}"
            lo = [v for v in lo if v is not None and np.isfinite(v)]
            hi = [v for v in hi if v is not None and np.isfinite(v)]
            if lo and hi:
                text += f" [{min(lo):.{digits}f}, {max(hi):.{digits}f}]"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def seeds_report_markdown(results: Sequence[TableResult]) -> str:
    """The seed summary of every protocol, then each seed's full report."""
    seeds = [r.budget["seed"] for r in results]
    first = results[0]
    out = [
        f"## {first.name}: {len(results)} training seeds ({', '.join(map(str, seeds))})",
        "",
        f"Data: {', '.join(first.data) or '(scenes given in memory)'}; {first.num_test_samples} test samples. "
        "Each cell: mean of the seeds' Avg. ± standard deviation over the seeds [widest per-seed 95 % "
        "bootstrap interval over samples].",
    ]
    groups = [g for g in first.rows[0].groups if all(g in r.groups for res in results for r in res.rows)]
    for protocol in first.budget["protocols"]:
        out += ["", f"Protocol `{protocol}`:", "", seeds_markdown(results, protocol)]
        for g in groups:
            n = first.rows[0].groups[g][protocol]["num_samples"]
            out += ["", f"Protocol `{protocol}`, the {n} test samples of {g} scenes:", ""]
            out.append(seeds_markdown(results, protocol, g))
    for res in results:
        out += ["", f"### seed {res.budget['seed']}", "", report_markdown(res)]
    return "\n".join(out) + "\n"


__all__ = [
    "BUDGET_DEFAULT",
    "BUDGET_QUICK",
    "TABLES",
    "Experiment",
    "ExperimentBudget",
    "Row",
    "TableResult",
    "report_markdown",
    "run_table",
    "seeds_markdown",
    "seeds_report_markdown",
    "table_markdown",
]

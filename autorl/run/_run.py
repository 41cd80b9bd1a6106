"""Executing one :class:`~autorl.run.RunSpec`: the only copy of distil → registry → train.

:func:`run` does Algorithm 2 for one configuration, top to bottom:

1. D_full from the :class:`~autorl.run.DatasetRef` (loaded once per process, see
   :class:`DatasetCache`);
2. D′ = the distilled subset (Algorithm 1, cached by key), unless ``spec.distill`` is ``None``;
3. the CVAE: decoupled — :meth:`CVAERegistry.get_or_train` (trained once per key by whichever
   worker claims it, reused frozen by everyone else); coupled — nothing here, stock PLAS
   trains it inside its warm-up;
4. PLAS on D_full (:func:`~autorl.policy.train_policy`) with an evaluation every
   ``eval_every`` policy steps, each passed to ``on_eval`` (a study reports and prunes there:
   returning ``True`` stops the run).

It returns a :class:`RunRecord` with every cost figure the study ledger and the reproduction's
run files need. A NaN/inf loss does not raise: the record says so (``non_finite``), so the
caller can still account for the CVAE it used (a study prunes such a trial).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from autorl.data import OfflineDataset, collect_to_file, import_to_file, load_dataset, split_episodes
from autorl.distill import distill_dataset
from autorl.errors import DatasetError, NonFiniteLossError, TrainingError
from autorl.latent import CVAEArtifact, CVAEConfig, CVAERegistry, fit_cvae
from autorl.policy import (
    CoupledCVAEConfig,
    EvalCallback,
    EvaluationResult,
    Evaluator,
    TrainResult,
    train_policy,
)
from autorl.run._spec import DatasetRef, RunSpec

if TYPE_CHECKING:
    import os

__all__ = ["CVAEUse", "DatasetCache", "RunRecord", "ensure_dataset", "prepare_cvae", "run"]

Log = Callable[[str], None]


def ensure_dataset(
    ref: DatasetRef,
    *,
    workers: int | None = None,
    progress: bool = True,
    extra: dict[str, Any] | None = None,
) -> OfflineDataset:
    """Load D_full from ``ref.path``, collecting it there first when the file is missing.

    Collection is deterministic for its seed, so workers on other machines that collect their
    own copy get the same fingerprint (and so the same CVAE keys).

    Args:
        ref: the dataset file and how to collect it.
        workers: rollout processes when ``ref.collect.workers`` is not set.
        progress: progress bars while collecting.
        extra: provenance written into the dataset's metadata (e.g. the study's name).

    Raises:
        DatasetError: the file is missing and ``ref.collect`` is None, or it is not a dataset, or it
            is not the dataset ``ref.fingerprint`` names.
    """
    path = Path(ref.path)
    if ref.source is not None:  # converted once, cached at path
        return _checked(import_to_file(ref.source, path, task=ref.task)[0], ref, made=False)
    if path.exists():
        return _checked(load_dataset(path), ref, made=False)
    c = ref.collect
    if c is None:
        raise DatasetError(f"{path}: no such dataset, and no collect settings to create it (add dataset.collect)")
    ds = collect_to_file(
        path,
        task=ref.task,
        behaviour=c.behaviour,
        n_episodes=c.episodes,
        seed=c.seed,
        workers=c.workers or workers,
        timesteps=c.timesteps,
        agents_dir=c.agents,
        ddpg_her=c.ddpg_her,
        progress=progress,
        extra=extra,
    )
    return _checked(ds, ref, made=True)


def _checked(ds: OfflineDataset, ref: DatasetRef, *, made: bool) -> OfflineDataset:
    """``ds``, if it is the dataset ``ref.fingerprint`` names (any, when it names none)."""
    if ref.fingerprint is None:
        return ds
    got = ds.fingerprint()
    if got == ref.fingerprint:
        return ds
    if made:
        why = "was collected here but differs from dataset.fingerprint"
        fix = "the collection is not what the fingerprint was taken of (other settings or versions): update dataset.fingerprint"
    else:
        why = "is not the dataset dataset.fingerprint names"
        fix = "restore the file (e.g. git checkout it), delete it to collect it anew, or update dataset.fingerprint"
    raise DatasetError(f"{ref.path}: fingerprint {got[:16]}… {why} ({ref.fingerprint[:16]}…); {fix}")


class DatasetCache:
    """D_full loaded once per process and path (a worker runs many trials on one dataset).

    A missing file is collected (or imported) first when its :class:`~autorl.run.DatasetRef`
    says how (:func:`ensure_dataset`). With a ``holdout`` split, :meth:`get` is the training
    part (all a run trains on) and :meth:`heldout` the episodes kept for off-policy evaluation.
    """

    def __init__(self) -> None:
        self._loaded: dict[tuple[str, Any], tuple[OfflineDataset, str]] = {}
        self._heldout: dict[tuple[str, Any], OfflineDataset] = {}

    def _entry(self, ref: DatasetRef) -> tuple[OfflineDataset, str]:
        key = (str(Path(ref.path).resolve()), ref.holdout)
        if key not in self._loaded:
            ds = ensure_dataset(ref, progress=False)
            if ref.holdout is not None:
                ds, self._heldout[key] = split_episodes(ds, ref.holdout, source=ref.path)
            self._loaded[key] = (ds, ds.fingerprint())
        return self._loaded[key]

    def get(self, ref: DatasetRef) -> OfflineDataset:
        """The loaded dataset of ``ref`` (its training part when it has a holdout split)."""
        return self._entry(ref)[0]

    def heldout(self, ref: DatasetRef) -> OfflineDataset:
        """The held-out episodes of ``ref`` (it must have a holdout split)."""
        if ref.holdout is None:
            raise DatasetError(f"{ref.path}: no holdout split was asked for")
        self._entry(ref)
        return self._heldout[(str(Path(ref.path).resolve()), ref.holdout)]

    def fingerprint(self, ref: DatasetRef) -> str:
        """Its fingerprint (hashed once)."""
        return self._entry(ref)[1]


@dataclass(frozen=True, kw_only=True, eq=False)
class CVAEUse:
    """The latent space a run used and what it cost."""

    key: str | None
    """Registry key (``None`` for the coupled baseline, whose CVAE lives inside PLAS)."""
    subset_key: str | None
    """Distilled-subset key of the data the CVAE trained on (``None``: D_full)."""
    reused: bool
    """The registry loaded an artifact trained earlier (by anyone) instead of training it."""
    steps: int
    """The CVAE's training updates (the artifact's record, or the coupled warm-up)."""
    seconds: float
    """Its training cost in seconds (the artifact's record, also when reused; the warm-up's)."""
    stop_reason: str
    """``plateau``, ``max_steps``, ``fixed``, or ``coupled``."""
    final_recon_loss: float | None
    """Mean reconstruction loss over the last window (``None`` for the coupled baseline)."""
    artifact: CVAEArtifact | None = None
    """The frozen artifact (decoupled), for its loss history and plateau checks."""

    @property
    def steps_trained(self) -> int:
        """CVAE updates this run spent (0 when reused)."""
        return 0 if self.reused else self.steps

    @property
    def seconds_trained(self) -> float:
        """CVAE seconds this run spent (0 when reused)."""
        return 0.0 if self.reused else self.seconds

    @property
    def seconds_saved(self) -> float:
        """The artifact's recorded cost when reused, else 0."""
        return self.seconds if self.reused else 0.0


@dataclass(frozen=True, kw_only=True, eq=False)
class RunRecord:
    """What one run produced and cost: everything the ledger and the run files need."""

    spec: RunSpec
    dataset_fingerprint: str
    cvae: CVAEUse
    distill_seconds: float
    """Seconds to distil (or load the cached subset)."""
    train: TrainResult | None
    """The PLAS run (``None`` when a loss became NaN/inf, see :attr:`non_finite`)."""
    non_finite: str | None = None
    """Why training stopped on a NaN/inf loss (``None``: it did not)."""
    wall_seconds: float = 0.0
    reference_step_seconds: float | None = None
    """Batched runs: seconds per step of stock single-trial PLAS on this worker
    (:func:`~autorl.policy.measure_policy_step_seconds`); ``None``: the run was single-trial."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def final_eval(self) -> EvaluationResult | None:
        return None if self.train is None else self.train.final_eval

    @property
    def stopped_early(self) -> bool:
        """``on_eval`` asked to stop (e.g. the trial was pruned) before the last step."""
        return self.train is not None and self.train.stop_reason == "callback"

    @property
    def policy(self) -> Any:
        """The trained PLAS learner (``None`` when training stopped on a NaN loss)."""
        return None if self.train is None else self.train.learner

    @property
    def policy_steps(self) -> int:
        return 0 if self.train is None else self.train.policy_steps

    @property
    def policy_seconds(self) -> float:
        return 0.0 if self.train is None else self.train.policy_seconds

    @property
    def eval_seconds(self) -> float:
        return 0.0 if self.train is None else self.train.eval_seconds

    @property
    def ope_seconds(self) -> float:
        """Seconds of off-policy evaluation (FQE fits) among the evaluations."""
        if self.train is None:
            return 0.0
        return float(sum(r.result.ope.seconds for r in self.train.evaluations if r.result.ope is not None))

    @property
    def planned_policy_steps(self) -> int:
        """The policy steps the run was to train (its warm-up excluded), pruned or not."""
        if isinstance(self.spec.cvae, CoupledCVAEConfig):
            return self.spec.steps - self.spec.cvae.resolve_warmup(self.spec.steps)
        return self.spec.steps

    @property
    def single_trial_policy_seconds(self) -> float:
        """Its policy steps priced at stock single-trial PLAS's rate (a batched run's share is less)."""
        if self.reference_step_seconds is None:
            return self.policy_seconds
        return self.policy_steps * self.reference_step_seconds


def prepare_cvae(
    spec: RunSpec,
    *,
    dataset: OfflineDataset,
    registry: CVAERegistry | None,
    consumer: str | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    log: Log | None = None,
) -> tuple[CVAEUse, float]:
    """Steps 2–3 of :func:`run`: D′ (cached by key) and the CVAE from the registry.

    Returns the :class:`CVAEUse` (for the coupled baseline a placeholder: its CVAE trains
    inside PLAS) and the seconds distillation took. Shared by :func:`run` and the batched
    runner, so a batched member gets its CVAE exactly as a single run does.
    """
    say: Log = log or (lambda _m: None)
    if not isinstance(spec.cvae, CVAEConfig):
        return (
            CVAEUse(
                key=None,
                subset_key=None,
                reused=False,
                steps=0,
                seconds=0.0,
                stop_reason="coupled",
                final_recon_loss=None,
            ),
            0.0,
        )
    if registry is None and spec.reuse_cvae:
        raise TrainingError("a decoupled run needs a CVAE registry (registry=CVAERegistry(storage, artifacts))")
    t0 = time.perf_counter()
    subset = (
        None if spec.distill is None else distill_dataset(dataset, spec.distill, cache_dir=cache_dir, progress=False)
    )
    distill_seconds = time.perf_counter() - t0
    source = subset.dataset if subset is not None else dataset
    source_key = subset.cache_key if subset is not None else None
    if not spec.reuse_cvae:  # the registry bypassed: this run's own CVAE, published nowhere
        artifact = fit_cvae(source, spec.cvae, progress=False, source_key=source_key)
        key, reused = artifact.key, False
    else:
        assert registry is not None
        built = registry.get_or_train(spec.cvae, source, consumer=consumer, source_key=source_key, progress=False)
        artifact, key, reused = built.artifact, built.key, bool(built.reused)
    cvae = CVAEUse(
        key=key,
        subset_key=source_key,
        reused=reused,
        steps=int(artifact.steps),
        seconds=float(artifact.seconds),
        stop_reason=str(artifact.stop_reason),
        final_recon_loss=float(artifact.final_recon_loss),
        artifact=artifact,
    )
    how = "reused" if reused else "trained" if spec.reuse_cvae else "trained (registry bypassed)"
    say(f"cvae {key[:10]} {how} ({cvae.steps} steps, {cvae.seconds:.1f}s)")
    return cvae, distill_seconds


def run(
    spec: RunSpec,
    *,
    registry: CVAERegistry | None,
    evaluator: Evaluator | None = None,
    on_eval: EvalCallback | None = None,
    consumer: str | None = None,
    datasets: DatasetCache | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    log: Log | None = None,
    num_threads: int | None = 1,
    out_dir: str | os.PathLike[str] | None = None,
    on_cvae: Callable[[CVAEUse], None] | None = None,
) -> RunRecord:
    """Run ``spec`` end to end: D′ → CVAE (registry) → PLAS on D_full → evaluations.

    Args:
        spec: the run.
        registry: where decoupled CVAEs come from (may be ``None`` for a coupled run).
        evaluator: an open evaluator to reuse (one per worker; its task must be the dataset's);
            ``None``: one is made from ``spec.evaluation`` and closed afterwards.
        on_eval: ``(policy_step, result) -> stop?`` after each evaluation.
        consumer: who uses the CVAE, recorded once per (key, consumer) by the registry.
        datasets: a per-process cache of loaded datasets (default: load afresh).
        cache_dir: the distilled-subset cache (default: none, distil every time).
        log: receives a line when the CVAE is ready.
        num_threads: torch threads for training (``None``: leave as is).
        out_dir: where the policy checkpoint goes (``None``: no files).
        on_cvae: called with the :class:`CVAEUse` as soon as the CVAE is ready, before the
            policy trains (a study records the trial's CVAE key there, so a running trial shows it).

    Raises:
        RegistryError, DatasetError, DistillError, TrainingError: as the stages raise them
        (a NaN/inf loss is reported in the record instead).
    """
    started = time.perf_counter()
    say: Log = log or (lambda _m: None)
    if isinstance(spec.cvae, CVAEConfig) and registry is None and spec.reuse_cvae:
        raise TrainingError("a decoupled run needs a CVAE registry (registry=CVAERegistry(storage, artifacts))")
    datasets = datasets or DatasetCache()
    dataset, fingerprint = datasets.get(spec.dataset), datasets.fingerprint(spec.dataset)

    cvae, distill_seconds = prepare_cvae(
        spec, dataset=dataset, registry=registry, consumer=consumer, cache_dir=cache_dir, log=say
    )
    latent: CVAEArtifact | CoupledCVAEConfig = cvae.artifact if cvae.artifact is not None else spec.cvae  # type: ignore[assignment]
    if on_cvae is not None:
        on_cvae(cvae)

    try:
        result = train_policy(
            dataset,
            latent=latent,
            steps=spec.steps,
            config=spec.policy,
            eval_every=spec.eval_every,
            evaluation=spec.evaluation,
            evaluator=evaluator,
            callback=on_eval,
            seed=spec.seed,
            num_threads=num_threads,
            out_dir=out_dir,
        )
    except NonFiniteLossError as exc:
        return RunRecord(
            spec=spec,
            dataset_fingerprint=fingerprint,
            cvae=cvae,
            distill_seconds=distill_seconds,
            train=None,
            non_finite=str(exc),
            wall_seconds=time.perf_counter() - started,
        )
    if cvae.key is None:  # coupled: the warm-up inside PLAS was the CVAE's training
        cvae = CVAEUse(
            key=None,
            subset_key=None,
            reused=False,
            steps=result.warmup_steps,
            seconds=result.warmup_seconds,
            stop_reason="coupled",
            final_recon_loss=None,
        )
    return RunRecord(
        spec=spec,
        dataset_fingerprint=fingerprint,
        cvae=cvae,
        distill_seconds=distill_seconds,
        train=result,
        wall_seconds=time.perf_counter() - started,
    )

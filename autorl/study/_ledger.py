"""The compute ledger: per-trial CVAE/policy/evaluation cost, in the study's own database.

One row per (study, trial number) in ``autorl_trial_compute``, next to Optuna's tables
(DESIGN.md §3 "Ledger"). The same metadata holds the runner's two coordination tables,
created with it: ``autorl_orphan_watch`` (:func:`autorl.study.reap_orphans`) and
``autorl_study_workers`` (each worker's number within its study, which seeds its sampler).
The study's compute saved is a query over the ledger:

* ``cvae_seconds_trained``: CVAE seconds actually spent (trials that trained their key);
* ``cvae_seconds_saved``: for every reuse, the artifact's recorded training cost;
* ``coupled_equivalent_seconds``: what the same trial would have cost as stock (coupled) PLAS:
  its own warm-up of 50% of its *planned* total steps (as many CVAE steps as planned policy
  steps: a pruned trial has paid all of it before its first evaluation), priced at the measured
  seconds per CVAE step of the trial's artifact, plus its policy steps at stock single-trial
  PLAS's rate (a batched trial's own policy seconds are its share of the batch: the worker
  measures the single-trial rate, ``reference_policy_seconds``), plus its evaluation seconds.
  A coupled study's own rows (``cvae_key = "coupled"``) are their actual cost.
  Checked against a measured coupled search by ``benchmarks/search.py`` (issue 14): the first
  form of the estimate (executed policy steps, the batch's share) was 45% low there.

An ``fqe`` objective's FQE fits are part of the evaluation seconds and also shown apart
(``ope_seconds``).

A trial of S training seeds (``budget.seeds_per_trial``) is one row of its S members' compute
summed (:meth:`TrialCompute.from_records`): its policy and evaluation seconds, and as coupled
equivalent S stock trials, each with its own warm-up; ``seeds`` says S (``NULL``: one seed).

Columns added after a table was first created (``planned_policy_steps``,
``reference_policy_seconds``, ``ope_seconds``, ``seeds``) are added to an older table when it is opened (``NULL`` in its old
rows, which are then priced as before).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import sqlalchemy as sa

from autorl._db import create_engine, release_engine, retrying

if TYPE_CHECKING:
    from autorl.run import RunRecord

__all__ = ["ComputeReport", "Ledger", "TrialCompute", "compute_report", "ensure_tables"]

COUPLED_KEY = "coupled"
"""``cvae_key`` of a coupled trial's row (stock PLAS: no registry key)."""

_metadata = sa.MetaData()

trial_compute = sa.Table(
    "autorl_trial_compute",
    _metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("study_name", sa.String(512), nullable=False),
    sa.Column("trial_number", sa.Integer, nullable=False),
    sa.Column("state", sa.String(16), nullable=False),
    sa.Column("cvae_key", sa.String(64), nullable=False),
    sa.Column("subset_key", sa.String(64), nullable=True),
    sa.Column("cvae_reused", sa.Boolean, nullable=False),
    sa.Column("cvae_steps", sa.Integer, nullable=False),
    sa.Column("cvae_seconds", sa.Float, nullable=False),
    sa.Column("cvae_seconds_saved", sa.Float, nullable=False),
    sa.Column("artifact_steps", sa.Integer, nullable=False),
    sa.Column("artifact_seconds", sa.Float, nullable=False),
    sa.Column("distill_seconds", sa.Float, nullable=False),
    sa.Column("policy_steps", sa.Integer, nullable=False),
    sa.Column("policy_seconds", sa.Float, nullable=False),
    sa.Column("eval_seconds", sa.Float, nullable=False),
    sa.Column("planned_policy_steps", sa.Integer, nullable=True),
    sa.Column("reference_policy_seconds", sa.Float, nullable=True),
    sa.Column("ope_seconds", sa.Float, nullable=True),
    sa.Column("seeds", sa.Integer, nullable=True),
    sa.Column("recorded_at", sa.Float, nullable=False),
    sa.UniqueConstraint("study_name", "trial_number", name="uq_autorl_trial_compute"),
)

orphan_watch = sa.Table(
    "autorl_orphan_watch",
    _metadata,
    # a RUNNING trial without a heartbeat, and when the reaper first saw it so (the database's clock)
    sa.Column("trial_id", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("study_name", sa.String(512), nullable=False, index=True),
    sa.Column("trial_number", sa.Integer, nullable=False),
    sa.Column("first_seen", sa.Float(precision=53), nullable=False),
)
"""Orphan candidates of :func:`autorl.study.reap_orphans` (``first_seen``: epoch seconds, DB time)."""

study_workers = sa.Table(
    "autorl_study_workers",
    _metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("study_name", sa.String(512), nullable=False),
    sa.Column("worker", sa.Integer, nullable=False),
    sa.Column("host", sa.String(255), nullable=False),
    sa.Column("pid", sa.Integer, nullable=False),
    sa.Column("joined_at", sa.Float(precision=53), nullable=False),
    sa.UniqueConstraint("study_name", "worker", name="uq_autorl_study_workers"),
)
"""One row per worker process that joined a study; ``worker`` is its number, unique within the study."""


def ensure_tables(engine: sa.Engine) -> None:
    """Create the study's tables (ledger, orphan watch, workers) if missing, retrying creation races."""
    # concurrent first-time creation on a fresh DB races (DESIGN.md §5): same retry as the registry's tables
    retrying("creating the study tables", lambda: _metadata.create_all(engine, checkfirst=True))
    retrying("adding the ledger's new columns", lambda: _add_missing_columns(engine))


_ADDED_COLUMNS = ("planned_policy_steps", "reference_policy_seconds", "ope_seconds", "seeds")


def _add_missing_columns(engine: sa.Engine) -> None:
    """``ALTER TABLE … ADD COLUMN`` for the ledger columns an older table lacks (nullable, no default)."""
    have = {c["name"] for c in sa.inspect(engine).get_columns(trial_compute.name)}
    for name in _ADDED_COLUMNS:
        if name in have:
            continue
        column = trial_compute.c[name]
        ddl = f"ALTER TABLE {trial_compute.name} ADD COLUMN {name} {column.type.compile(engine.dialect)}"
        try:
            with engine.begin() as conn:
                conn.execute(sa.text(ddl))
        except sa.exc.SQLAlchemyError:  # another worker added it first
            if name not in {c["name"] for c in sa.inspect(engine).get_columns(trial_compute.name)}:
                raise


@dataclass(frozen=True, kw_only=True)
class TrialCompute:
    """What one trial spent (seconds are wall-clock in the worker)."""

    study_name: str
    trial_number: int
    state: str
    cvae_key: str
    subset_key: str | None
    cvae_reused: bool
    cvae_steps: int
    """CVAE steps trained by this trial (0 when reused)."""
    cvae_seconds: float
    """CVAE seconds spent by this trial (0 when reused)."""
    cvae_seconds_saved: float
    """The artifact's recorded training cost when reused, else 0."""
    artifact_steps: int
    artifact_seconds: float
    distill_seconds: float
    policy_steps: int
    policy_seconds: float
    eval_seconds: float
    planned_policy_steps: int | None = None
    """Policy steps the trial was to train (``None`` in rows written before this column)."""
    reference_policy_seconds: float | None = None
    """Its policy steps at stock single-trial PLAS's rate (batched trials; ``None``: = policy_seconds)."""
    ope_seconds: float | None = None
    """Of ``eval_seconds``, the FQE fits of an ``fqe`` objective (``None``: none, or an older row)."""
    seeds: int | None = None
    """Training seeds the row sums (``budget.seeds_per_trial``; ``None``: one)."""

    @property
    def actual_seconds(self) -> float:
        return self.distill_seconds + self.cvae_seconds + self.policy_seconds + self.eval_seconds

    @property
    def coupled_equivalent_seconds(self) -> float:
        if self.cvae_key == COUPLED_KEY:  # it was stock PLAS: its cost is the coupled cost
            return self.actual_seconds
        per_step = self.artifact_seconds / self.artifact_steps if self.artifact_steps else 0.0
        warmup = self.planned_policy_steps if self.planned_policy_steps is not None else self.policy_steps
        policy = self.reference_policy_seconds if self.reference_policy_seconds is not None else self.policy_seconds
        return warmup * per_step + policy + self.eval_seconds

    @classmethod
    def from_record(cls, record: RunRecord, *, study_name: str, trial_number: int, state: str) -> TrialCompute:
        """The ledger row of one trial's run."""
        c = record.cvae
        return cls(
            study_name=study_name,
            trial_number=trial_number,
            state=state,
            cvae_key=c.key or COUPLED_KEY,
            subset_key=c.subset_key,
            cvae_reused=c.reused,
            cvae_steps=c.steps_trained,
            cvae_seconds=c.seconds_trained,
            cvae_seconds_saved=c.seconds_saved,
            artifact_steps=c.steps,
            artifact_seconds=c.seconds,
            distill_seconds=record.distill_seconds,
            policy_steps=record.policy_steps,
            policy_seconds=record.policy_seconds,
            eval_seconds=record.eval_seconds,
            planned_policy_steps=record.planned_policy_steps,
            reference_policy_seconds=None
            if record.reference_step_seconds is None
            else record.single_trial_policy_seconds,
            ope_seconds=record.ope_seconds or None,
        )

    @classmethod
    def from_records(cls, records: list[RunRecord], *, study_name: str, trial_number: int, state: str) -> TrialCompute:
        """The ledger row of a trial of several training seeds: its members' compute summed.

        The CVAE (one per trial, shared by its seeds) is counted once, from the first member; the
        policy steps, planned steps, policy, single-trial-reference, evaluation and FQE seconds are
        the members' sums, so the coupled equivalent prices one stock trial per seed."""
        rows = [cls.from_record(r, study_name=study_name, trial_number=trial_number, state=state) for r in records]
        if len(rows) == 1:
            return rows[0]
        first = rows[0]

        def total(name: str) -> Any:
            values = [getattr(r, name) for r in rows]
            return None if any(v is None for v in values) else sum(values)

        return dataclasses.replace(
            first,
            policy_steps=sum(r.policy_steps for r in rows),
            policy_seconds=sum(r.policy_seconds for r in rows),
            eval_seconds=sum(r.eval_seconds for r in rows),
            planned_policy_steps=total("planned_policy_steps"),
            reference_policy_seconds=total("reference_policy_seconds"),
            ope_seconds=total("ope_seconds") or None,
            seeds=len(rows),
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["actual_seconds"] = self.actual_seconds
        d["coupled_equivalent_seconds"] = self.coupled_equivalent_seconds
        return d


class Ledger:
    """Writes and reads ``autorl_trial_compute`` in the database at ``url``."""

    def __init__(self, url: str) -> None:
        self._engine = create_engine(url)
        ensure_tables(self._engine)

    def record(self, row: TrialCompute) -> None:
        """Insert or replace the row of (study, trial number): a retried write never double-counts."""
        values = {**asdict(row), "recorded_at": time.time()}
        with self._engine.begin() as conn:
            conn.execute(
                trial_compute.delete().where(
                    (trial_compute.c.study_name == row.study_name) & (trial_compute.c.trial_number == row.trial_number)
                )
            )
            conn.execute(trial_compute.insert().values(**values))

    def rows(self, study_name: str) -> list[TrialCompute]:
        with self._engine.connect() as conn:
            result = conn.execute(
                sa.select(trial_compute)
                .where(trial_compute.c.study_name == study_name)
                .order_by(trial_compute.c.trial_number)
            )
            fields = set(TrialCompute.__dataclass_fields__)
            return [TrialCompute(**{k: v for k, v in r._mapping.items() if k in fields}) for r in result]

    def referenced_keys(self) -> set[str]:
        with self._engine.connect() as conn:
            return {r[0] for r in conn.execute(sa.select(trial_compute.c.cvae_key).distinct())}

    def dispose(self) -> None:
        release_engine(self._engine)


@dataclass(frozen=True, kw_only=True)
class ComputeReport:
    """A study's compute, per trial and in total (``autorl compute``)."""

    study_name: str
    trials: list[TrialCompute]

    @property
    def totals(self) -> dict[str, Any]:
        t = self.trials
        actual = sum(r.actual_seconds for r in t)
        coupled = sum(r.coupled_equivalent_seconds for r in t)
        return {
            "study_name": self.study_name,
            "n_trials": len(t),
            "cvae_trainings": sum(1 for r in t if not r.cvae_reused),
            "cvae_reuses": sum(1 for r in t if r.cvae_reused),
            "distinct_cvae_keys": len({r.cvae_key for r in t}),
            "cvae_steps_trained": sum(r.cvae_steps for r in t),
            "cvae_seconds_trained": sum(r.cvae_seconds for r in t),
            "cvae_seconds_saved": sum(r.cvae_seconds_saved for r in t),
            "policy_seconds": sum(r.policy_seconds for r in t),
            "eval_seconds": sum(r.eval_seconds for r in t),
            "ope_seconds": sum(r.ope_seconds or 0.0 for r in t),
            "actual_seconds": actual,
            "coupled_equivalent_seconds": coupled,
            "cost_ratio_vs_coupled": actual / coupled if coupled else None,
        }

    def to_dict(self) -> dict[str, Any]:
        return {**self.totals, "trials": [r.to_dict() for r in self.trials]}


def compute_report(url: str, study_name: str) -> ComputeReport:
    """Read the ledger of ``study_name`` from the database at ``url``."""
    ledger = Ledger(url)
    try:
        return ComputeReport(study_name=study_name, trials=ledger.rows(study_name))
    finally:
        ledger.dispose()

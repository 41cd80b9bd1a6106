"""Worker numbers unique within a study, and the sampler seeds made from them (autorl.study._workers)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import optuna
import pytest
import sqlalchemy as sa

from autorl.study._optuna import build_sampler
from autorl.study._spec import OptunaComponentSpec
from autorl.study._workers import register_worker, worker_seed


def _register_many(url: str, n: int) -> list[int]:
    register_worker(url, "other-study")  # numbers are per study
    with ThreadPoolExecutor(max_workers=n) as pool:
        return list(pool.map(lambda _i: register_worker(url, "s"), range(n)))


def test_workers_joining_at_once_get_distinct_numbers(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'w.db'}"
    assert sorted(_register_many(url, 8)) == list(range(1, 9))
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        rows = conn.execute(sa.text("SELECT study_name, worker, host, pid FROM autorl_study_workers")).all()
    engine.dispose()
    assert sorted((s, w) for s, w, _h, _p in rows) == [("other-study", 1)] + [("s", i) for i in range(1, 9)]


@pytest.mark.postgres
def test_workers_joining_at_once_get_distinct_numbers_postgres(postgres_url: str) -> None:
    assert sorted(_register_many(postgres_url, 8)) == list(range(1, 9))


def _first_draws(sampler: optuna.samplers.BaseSampler, n: int = 3) -> list[float]:
    study = optuna.create_study(sampler=sampler)
    return [study.ask().suggest_float("x", 0.0, 1.0) for _ in range(n)]


@pytest.mark.parametrize("name", ["TPESampler", "RandomSampler", "QMCSampler"])
def test_a_seeded_sampler_draws_differently_per_worker_and_reproducibly(name: str) -> None:
    spec = OptunaComponentSpec(name=name, kwargs={"seed": 0})
    one, two = (_first_draws(build_sampler(spec, seed=7, worker=w)) for w in (1, 2))
    assert one != two
    assert _first_draws(build_sampler(spec, seed=7, worker=1)) == one  # reproducible for a worker number
    # the spec's kwargs.seed is the base when given, else the spec's seed
    assert _first_draws(build_sampler(OptunaComponentSpec(name=name), seed=0, worker=1)) == one
    assert _first_draws(build_sampler(OptunaComponentSpec(name=name), seed=5, worker=1)) != one


def test_worker_seed_is_seed_sequence_of_seed_and_worker() -> None:
    assert worker_seed(0, 1) == int(np.random.SeedSequence([0, 1]).generate_state(1)[0])
    assert len({worker_seed(0, w) for w in range(1, 200)}) == 199
    assert worker_seed(-1, 1) == worker_seed(2**64 - 1, 1)  # negative seeds are accepted


def test_validation_keeps_the_spec_s_seed() -> None:
    spec = OptunaComponentSpec(name="RandomSampler", kwargs={"seed": 3})
    assert _first_draws(build_sampler(spec, seed=0)) == _first_draws(optuna.samplers.RandomSampler(seed=3))
    assert _first_draws(
        build_sampler(OptunaComponentSpec(name="GridSampler", kwargs={"search_space": {"x": [0.5]}}), seed=1, worker=2),
        1,
    ) == [0.5]

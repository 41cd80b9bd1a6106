"""``run()``: D′ → CVAE (registry) → PLAS on D_full → evaluations, and its cost record.

Tiny synthetic FetchReachDense data (6 episodes), a 16-unit CVAE trained for 20 updates, 20 PLAS
steps evaluated every 10 with 1 episode: each run takes about a second.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

import autorl.run._run as run_module
from autorl.data import OfflineDataset, load_dataset
from autorl.distill import distill_dataset
from autorl.errors import ConfigError, DatasetError, NonFiniteLossError, TrainingError
from autorl.latent import CVAERegistry
from autorl.policy import CoupledCVAEConfig, EvaluationResult, PolicyEvaluator
from autorl.run import CollectConfig, CVAEUse, DatasetCache, DatasetRef, RunRecord, RunSpec, ensure_dataset, run

MakeSpec = Callable[..., RunSpec]
TASK = "FetchReachDense"


def _spy(monkeypatch: pytest.MonkeyPatch, name: str) -> list[tuple[tuple[Any, ...], dict[str, Any]]]:
    """Wrap ``autorl.run._run.<name>``, recording each call's arguments."""
    calls: list[tuple[tuple[Any, ...], dict[str, Any]]] = []
    real = getattr(run_module, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        calls.append((args, kwargs))
        return real(*args, **kwargs)

    monkeypatch.setattr(run_module, name, wrapper)
    return calls


# -- decoupled: the registry trains once, every later run reuses -----------------------------
def test_decoupled_run_trains_the_cvae_once_then_reuses_it(make_spec: MakeSpec, registry: CVAERegistry) -> None:
    spec = make_spec()
    lines: list[str] = []
    first = run(spec, registry=registry, log=lines.append)
    second = run(spec, registry=registry, log=lines.append)

    a, b = first.cvae, second.cvae
    assert isinstance(a, CVAEUse)
    assert a.key is not None
    assert len(a.key) == 64
    assert a.key == b.key
    assert a.subset_key is not None  # trained on the distilled subset D′
    assert a.subset_key == b.subset_key
    assert (a.reused, b.reused) == (False, True)
    assert a.stop_reason == b.stop_reason == "fixed"
    assert a.steps == b.steps == 20  # the artifact's record, also when reused

    # what each run spent / saved
    assert a.steps_trained == 20
    assert a.seconds > 0
    assert a.seconds_trained == a.seconds
    assert a.seconds_saved == 0.0
    assert b.steps_trained == 0
    assert b.seconds_trained == 0.0
    assert b.seconds_saved == pytest.approx(a.seconds)
    assert b.seconds == pytest.approx(a.seconds)  # the recorded cost, not the (fast) load

    assert a.final_recon_loss is not None
    assert math.isfinite(a.final_recon_loss)
    assert a.artifact is not None
    assert a.artifact.key == a.key
    assert first.train is not None
    assert first.train.cvae_key == a.key
    assert first.train.mode == "decoupled"
    assert [e.key for e in registry.list()] == [a.key]  # one artifact, not two
    assert len(lines) == 2
    assert "trained" in lines[0]
    assert "reused" in lines[1]
    assert lines[0].startswith(f"cvae {a.key[:10]}")


def test_bypassing_the_registry_trains_a_cvae_per_run_and_publishes_nothing(
    make_spec: MakeSpec, registry: CVAERegistry
) -> None:
    """``reuse_cvae=False`` (the no-reuse ablation): each run trains the same key's CVAE itself, the
    registry stays empty, and the weights equal the registry's (the key's inputs fix them)."""
    spec = dataclasses.replace(make_spec(), reuse_cvae=False)
    first, second = run(spec, registry=None), run(spec, registry=registry)
    assert (first.cvae.reused, second.cvae.reused) == (False, False)
    assert first.cvae.steps_trained == second.cvae.steps_trained == 20 and first.cvae.seconds_saved == 0.0
    assert registry.list() == []  # nothing published, no use recorded
    shared = run(make_spec(), registry=registry).cvae
    assert shared.key == first.cvae.key and not shared.reused
    assert first.cvae.artifact is not None and shared.artifact is not None
    for name, tensor in shared.artifact.decoder_state.items():
        assert (first.cvae.artifact.decoder_state[name] == tensor).all(), name
    assert spec.to_dict()["reuse_cvae"] is False
    with pytest.raises(ConfigError, match="reuse_cvae"):
        dataclasses.replace(spec, reuse_cvae="no")


def test_run_record_accounts_for_the_policy_run(make_spec: MakeSpec, registry: CVAERegistry, tiny_h5: Path) -> None:
    spec = make_spec()
    record = run(spec, registry=registry)
    assert isinstance(record, RunRecord)
    assert record.spec is spec
    assert record.dataset_fingerprint == load_dataset(tiny_h5).fingerprint()
    assert record.non_finite is None
    assert record.train is not None
    assert record.policy_steps == 20
    assert record.train.warmup_steps == 0
    assert not record.stopped_early
    assert [e.policy_step for e in record.train.evaluations] == [10, 20]
    assert record.final_eval is record.train.final_eval
    assert isinstance(record.final_eval, EvaluationResult)
    assert record.final_eval.episode_rewards.shape == (1, 1)  # spec.evaluation: 1 seed × 1 episode
    assert record.policy_seconds == record.train.policy_seconds > 0
    assert record.eval_seconds == record.train.eval_seconds > 0
    assert record.distill_seconds >= 0
    assert record.wall_seconds >= record.policy_seconds + record.eval_seconds
    assert record.extra == {}


def test_distill_none_trains_the_cvae_on_d_full(make_spec: MakeSpec, registry: CVAERegistry, tiny_h5: Path) -> None:
    full = run(make_spec(distill=None), registry=registry)
    subset = run(make_spec(), registry=registry)
    assert full.cvae.subset_key is None
    assert full.cvae.reused is False
    assert full.cvae.key == registry.key_for(make_spec().cvae, load_dataset(tiny_h5))  # keyed by D_full
    assert full.cvae.artifact is not None
    assert full.cvae.artifact.metadata["dataset"]["episodes"] == 6
    # the distilled run is a different CVAE (different data), trained, not reused
    assert subset.cvae.subset_key is not None
    assert subset.cvae.key != full.cvae.key
    assert subset.cvae.reused is False
    assert full.distill_seconds < 1.0  # nothing distilled
    # and it trained on D′ itself (the subset's episodes), not on D_full under D′'s key
    d_prime = distill_dataset(load_dataset(tiny_h5), make_spec().distill, progress=False)
    assert subset.cvae.subset_key == d_prime.cache_key
    assert subset.cvae.artifact is not None
    trained_on = subset.cvae.artifact.metadata["dataset"]
    assert trained_on["episodes"] == d_prime.dataset.n_episodes < 6
    assert trained_on["source_key"] == d_prime.cache_key


def test_consumer_is_recorded_by_the_registry(make_spec: MakeSpec, registry: CVAERegistry) -> None:
    spec = make_spec(eval_every=0, steps=5)
    first = run(spec, registry=registry, consumer="study#0")
    run(spec, registry=registry, consumer="study#1")
    assert first.cvae.key is not None
    uses = {u.consumer: u for u in registry.uses(first.cvae.key)}
    assert set(uses) == {"study#0", "study#1"}
    assert uses["study#0"].reused is False
    assert uses["study#1"].reused is True


def test_decoupled_run_without_registry_raises(make_spec: MakeSpec) -> None:
    with pytest.raises(TrainingError, match="needs a CVAE registry"):
        run(make_spec(), registry=None)


# -- coupled: the warm-up inside PLAS is the CVAE's cost ------------------------------------
def test_coupled_run_reports_its_warmup_as_the_cvae_cost(make_spec: MakeSpec) -> None:
    spec = make_spec(distill=None, cvae=CoupledCVAEConfig(hidden_units=(16,), warmup_steps=6), eval_every=7)
    record = run(spec, registry=None)
    cvae, train = record.cvae, record.train
    assert train is not None
    assert train.mode == "coupled"
    assert cvae.stop_reason == "coupled"
    assert cvae.key is None
    assert cvae.subset_key is None
    assert cvae.artifact is None
    assert cvae.final_recon_loss is None
    assert cvae.reused is False
    assert cvae.steps == train.warmup_steps == 6
    assert cvae.steps_trained == 6
    assert cvae.seconds == train.warmup_seconds > 0
    assert cvae.seconds_saved == 0.0
    assert record.policy_steps == 14  # steps include the warm-up
    assert [e.policy_step for e in train.evaluations] == [7, 14]


def test_coupled_run_default_warmup_fraction(make_spec: MakeSpec, registry: CVAERegistry) -> None:
    spec = make_spec(distill=None, cvae=CoupledCVAEConfig(hidden_units=(16,)), eval_every=0)
    record = run(spec, registry=registry)  # a registry is allowed, and unused
    assert record.cvae.steps == 10  # 0.5 × 20
    assert record.policy_steps == 10
    assert registry.list() == []


# -- on_eval: called at every evaluation, True stops ----------------------------------------
def test_on_eval_is_called_at_every_eval_step(make_spec: MakeSpec, registry: CVAERegistry) -> None:
    calls: list[tuple[int, EvaluationResult]] = []

    def on_eval(step: int, result: EvaluationResult) -> bool:
        calls.append((step, result))
        return False

    record = run(make_spec(steps=30, eval_every=10), registry=registry, on_eval=on_eval)
    assert [s for s, _ in calls] == [10, 20, 30]
    assert all(isinstance(r, EvaluationResult) for _, r in calls)
    assert record.train is not None
    assert calls[-1][1] is record.final_eval
    assert not record.stopped_early
    assert record.policy_steps == 30


def test_on_eval_returning_true_stops_early(make_spec: MakeSpec, registry: CVAERegistry) -> None:
    steps: list[int] = []

    def on_eval(step: int, _result: EvaluationResult) -> bool:
        steps.append(step)
        return True

    record = run(make_spec(steps=30, eval_every=10), registry=registry, on_eval=on_eval)
    assert steps == [10]
    assert record.stopped_early
    assert record.train is not None
    assert record.train.stop_reason == "callback"
    assert record.policy_steps == 10
    assert len(record.train.evaluations) == 1


def test_stop_at_the_last_evaluation_is_not_early(make_spec: MakeSpec, registry: CVAERegistry) -> None:
    record = run(make_spec(), registry=registry, on_eval=lambda step, _r: step == 20)
    assert not record.stopped_early
    assert record.policy_steps == 20


# -- NaN/inf: a record, not an exception ----------------------------------------------------
def _raise_non_finite(*_args: Any, **_kwargs: Any) -> Any:
    raise NonFiniteLossError("critic loss became nan at step 3")


def test_non_finite_loss_gives_a_record(
    make_spec: MakeSpec, registry: CVAERegistry, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(run_module, "train_policy", _raise_non_finite)
    record = run(make_spec(), registry=registry)
    assert record.non_finite == "critic loss became nan at step 3"
    assert record.train is None
    assert record.final_eval is None
    assert not record.stopped_early
    assert (record.policy_steps, record.policy_seconds, record.eval_seconds) == (0, 0.0, 0.0)
    # the CVAE it used is still accounted for (trained here, so a later run reuses it)
    assert record.cvae.key is not None
    assert record.cvae.reused is False
    assert record.cvae.steps_trained == 20
    assert record.wall_seconds > 0


def test_non_finite_loss_in_a_coupled_run(make_spec: MakeSpec, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(run_module, "train_policy", _raise_non_finite)
    record = run(make_spec(distill=None, cvae=CoupledCVAEConfig(hidden_units=(16,))), registry=None)
    assert record.non_finite is not None
    assert record.train is None
    assert (record.cvae.key, record.cvae.stop_reason) == (None, "coupled")


def test_other_training_errors_propagate(
    make_spec: MakeSpec, registry: CVAERegistry, monkeypatch: pytest.MonkeyPatch
) -> None:
    def bad(*_args: Any, **_kwargs: Any) -> Any:
        raise TrainingError("artifact does not fit")

    monkeypatch.setattr(run_module, "train_policy", bad)
    with pytest.raises(TrainingError, match="artifact does not fit"):
        run(make_spec(), registry=registry)


# -- wiring: the spec reaches train_policy, options pass through ----------------------------
def test_spec_and_options_reach_train_policy(
    make_spec: MakeSpec, registry: CVAERegistry, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    calls = _spy(monkeypatch, "train_policy")
    spec = make_spec(seed=3, steps=12, eval_every=6)
    with PolicyEvaluator(TASK, spec.evaluation) as evaluator:
        record = run(spec, registry=registry, evaluator=evaluator, num_threads=1, out_dir=tmp_path / "out")
        assert evaluator._venv is not None  # run leaves the caller's evaluator open (its envs reused)
    ((args, kwargs),) = calls
    dataset = args[0]
    assert isinstance(dataset, OfflineDataset)
    assert dataset.n_episodes == 6  # the policy trains on D_full, not on D′
    assert kwargs["latent"] is record.cvae.artifact
    assert (kwargs["steps"], kwargs["eval_every"], kwargs["seed"]) == (12, 6, 3)
    assert kwargs["config"] is spec.policy
    assert kwargs["evaluation"] is spec.evaluation
    assert kwargs["evaluator"] is evaluator
    assert kwargs["out_dir"] == tmp_path / "out"
    assert record.train is not None
    assert record.train.checkpoint is not None
    assert Path(record.train.checkpoint).is_file()


def test_cache_dir_keeps_the_distilled_subset(make_spec: MakeSpec, registry: CVAERegistry, tmp_path: Path) -> None:
    cache = tmp_path / "subsets"
    spec = make_spec(eval_every=0, steps=2)
    first = run(spec, registry=registry, cache_dir=cache)
    assert cache.is_dir()
    assert any(cache.rglob("*"))
    second = run(spec, registry=registry, cache_dir=cache)
    assert first.cvae.subset_key == second.cvae.subset_key
    assert second.cvae.reused


# -- DatasetCache ---------------------------------------------------------------------------
def test_dataset_cache_loads_once_per_path(tiny_h5: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    loads = _spy(monkeypatch, "load_dataset")
    hashes: list[str] = []
    real_fp = OfflineDataset.fingerprint

    def counting_fp(self: OfflineDataset) -> str:
        out = real_fp(self)
        hashes.append(out)
        return out

    monkeypatch.setattr(OfflineDataset, "fingerprint", counting_fp)
    cache = DatasetCache()
    ref = DatasetRef(path=str(tiny_h5), task=TASK)
    ds = cache.get(ref)
    hashed = len(hashes)  # load_dataset verifies the file's fingerprint, the cache keeps one
    assert hashed >= 1
    assert cache.get(ref) is ds
    fp = cache.fingerprint(ref)
    assert cache.fingerprint(ref) == fp
    assert fp == real_fp(ds)
    # the same file by another spelling (cwd is tmp_path) is the same entry
    assert Path.cwd() == tmp_path
    assert cache.get(DatasetRef(path="reach.h5", task=TASK)) is ds
    assert cache.get(DatasetRef(path=f"{tmp_path}/./reach.h5", task=TASK)) is ds
    assert cache.fingerprint(DatasetRef(path="reach.h5", task=TASK)) == fp
    assert len(loads) == 1
    assert len(hashes) == hashed  # never hashed again

    other = tmp_path / "copy.h5"
    other.write_bytes(tiny_h5.read_bytes())
    assert cache.get(DatasetRef(path=str(other), task=TASK)) is not ds
    assert len(loads) == 2
    assert DatasetCache().get(ref) is not ds  # a cache per process, not a global


def test_dataset_cache_missing_file_without_collect(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    loads = _spy(monkeypatch, "load_dataset")
    cache = DatasetCache()
    ref = DatasetRef(path=str(tmp_path / "missing.h5"), task=TASK)
    with pytest.raises(DatasetError, match=r"missing\.h5: no such dataset"):
        cache.get(ref)
    with pytest.raises(DatasetError):
        cache.fingerprint(ref)
    assert loads == []
    assert not (tmp_path / "missing.h5").exists()


def test_dataset_cache_collects_a_missing_file_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    collects = _spy(monkeypatch, "collect_to_file")
    loads = _spy(monkeypatch, "load_dataset")
    path = tmp_path / "collected.h5"
    ref = DatasetRef(path=str(path), task=TASK, collect=CollectConfig(episodes=4, workers=1))
    cache = DatasetCache()
    ds = cache.get(ref)
    assert path.is_file()
    assert ds.n_episodes == 4
    assert cache.fingerprint(ref) == ds.fingerprint()
    assert cache.get(ref) is ds
    assert len(collects) == 1
    assert collects[0][1]["progress"] is False  # a worker's cache collects quietly
    assert loads == []  # the collected dataset itself, not a re-read of the file


def test_run_uses_the_given_cache(make_spec: MakeSpec, registry: CVAERegistry, monkeypatch: pytest.MonkeyPatch) -> None:
    loads = _spy(monkeypatch, "load_dataset")
    cache = DatasetCache()
    spec = make_spec(eval_every=0, steps=2)
    a = run(spec, registry=registry, datasets=cache)
    b = run(spec, registry=registry, datasets=cache)
    assert len(loads) == 1
    assert a.dataset_fingerprint == b.dataset_fingerprint
    run(spec, registry=registry)  # no cache given: loads afresh
    assert len(loads) == 2


def test_run_on_a_missing_dataset_raises(make_spec: MakeSpec, registry: CVAERegistry, tmp_path: Path) -> None:
    spec = make_spec(dataset=DatasetRef(path=str(tmp_path / "nope.h5"), task=TASK))
    with pytest.raises(DatasetError, match="no such dataset"):
        run(spec, registry=registry)
    assert registry.list() == []  # failed before any CVAE work


def test_run_collects_a_missing_dataset_its_ref_describes(
    make_spec: MakeSpec, registry: CVAERegistry, tmp_path: Path
) -> None:
    path = tmp_path / "new" / "reach.h5"
    ref = DatasetRef(path=str(path), task=TASK, collect=CollectConfig(episodes=4, workers=1))
    record = run(make_spec(dataset=ref, eval_every=0, steps=2), registry=registry)
    assert path.is_file()
    assert record.dataset_fingerprint == load_dataset(path).fingerprint()


# -- ensure_dataset -------------------------------------------------------------------------
def test_ensure_dataset_loads_an_existing_file(tiny_h5: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    collects = _spy(monkeypatch, "collect_to_file")
    ds = ensure_dataset(DatasetRef(path=str(tiny_h5), task=TASK, collect=CollectConfig(episodes=4)))
    assert ds.n_episodes == 6  # the file's, not a fresh collection of 4
    assert ds.fingerprint() == load_dataset(tiny_h5).fingerprint()
    assert collects == []


def test_ensure_dataset_missing_without_collect(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    collects = _spy(monkeypatch, "collect_to_file")
    path = tmp_path / "missing.h5"
    with pytest.raises(DatasetError, match=r"missing\.h5: no such dataset.*dataset\.collect"):
        ensure_dataset(DatasetRef(path=str(path), task=TASK))
    assert collects == []
    assert not path.exists()


def test_ensure_dataset_rejects_a_file_that_is_not_a_dataset(tmp_path: Path) -> None:
    path = tmp_path / "junk.h5"
    path.write_text("not hdf5")
    with pytest.raises(DatasetError):
        ensure_dataset(DatasetRef(path=str(path), task=TASK, collect=CollectConfig(episodes=4)))
    assert path.read_text() == "not hdf5"  # not overwritten by a collection


def test_ensure_dataset_passes_the_collect_settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[Path, dict[str, Any]]] = []
    sentinel = object()

    def fake(path: Any, **kwargs: Any) -> Any:
        calls.append((Path(path), kwargs))
        return sentinel

    monkeypatch.setattr(run_module, "collect_to_file", fake)
    c = CollectConfig(behaviour="ddpg-her", episodes=7, seed=5, workers=None, timesteps=123)
    ref = DatasetRef(path=str(tmp_path / "push.h5"), task="FetchPushDense", collect=c)
    assert ensure_dataset(ref, workers=3, progress=False, extra={"study": "s"}) is sentinel
    ensure_dataset(DatasetRef(path=ref.path, task=ref.task, collect=dataclasses.replace(c, workers=2)), workers=3)
    (p1, k1), (_, k2) = calls
    assert p1 == tmp_path / "push.h5"
    assert k1 == {
        "task": "FetchPushDense",
        "behaviour": "ddpg-her",
        "n_episodes": 7,
        "seed": 5,
        "workers": 3,  # the caller's default when the spec leaves it open
        "timesteps": 123,
        "agents_dir": None,  # <stem>-agents beside the file
        "ddpg_her": None,  # the paper's DDPG+HER settings
        "progress": False,
        "extra": {"study": "s"},
    }
    assert k2["workers"] == 2  # the spec's own setting wins
    recipe = dataclasses.replace(c, ddpg_her={"train_reward": "sparse"})  # type: ignore[arg-type]
    ensure_dataset(DatasetRef(path=ref.path, task=ref.task, collect=recipe), workers=3)
    assert calls[-1][1]["ddpg_her"] == recipe.ddpg_her and recipe.ddpg_her.train_reward == "sparse"  # type: ignore[union-attr]
    assert k2["progress"] is True


def test_ensure_dataset_collects_when_missing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "reach" / "collected.h5"
    ref = DatasetRef(path=str(path), task=TASK, collect=CollectConfig(behaviour="scripted", episodes=4, seed=1))
    collects = _spy(monkeypatch, "collect_to_file")
    ds = ensure_dataset(ref, workers=1, progress=False, extra={"study": "unit"})
    assert path.is_file()
    assert len(collects) == 1
    assert ds.n_episodes == 4
    assert ds.metadata.task == TASK
    again = ensure_dataset(ref, workers=1, progress=False)  # now on disk: loaded, not collected
    assert len(collects) == 1
    assert again.fingerprint() == ds.fingerprint()

    # deterministic for its seed: another machine collecting its own copy gets the same file
    other = DatasetRef(path=str(tmp_path / "elsewhere.h5"), task=TASK, collect=ref.collect)
    assert ensure_dataset(other, workers=1, progress=False, extra={"study": "unit"}).fingerprint() == ds.fingerprint()


def test_collect_agents_names_the_behaviour_agents_and_committed_ones_train_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``dataset.collect.agents`` (the quickstart's committed agents): the rollout uses them as they are."""
    import shutil

    from autorl.data._ddpg_her import _trainer

    agents = tmp_path / "agents"
    shutil.copytree(Path(__file__).resolve().parents[2] / "studies" / "agents" / "FetchReachDense-ddpg", agents)
    monkeypatch.setattr(_trainer, "_Trainer", None)  # any training would fail loudly
    path = tmp_path / "reach.h5"
    collect = CollectConfig(behaviour="ddpg-her", episodes=4, workers=1, agents=str(agents))
    ds = ensure_dataset(DatasetRef(path=str(path), task=TASK, collect=collect), progress=False)
    assert ds.n_episodes == 4
    assert ds.metadata.extra["agents_dir"] == str(agents)
    assert not (tmp_path / "reach-agents").exists()
    assert collect.to_dict()["agents"] == str(agents)
    assert "agents" not in CollectConfig(behaviour="ddpg-her").to_dict()  # older records describe the same


@pytest.mark.parametrize(
    ("kwargs", "problem"),
    [
        ({"behaviour": "ddpg-her", "agents": ""}, "must be a directory path"),
        ({"behaviour": "scripted", "agents": "x"}, "only applies to behaviour ddpg-her or sac"),
    ],
)
def test_collect_agents_bad_input_names_the_field(kwargs: dict[str, object], problem: str) -> None:
    with pytest.raises(ConfigError, match=rf"agents.*{problem}"):
        CollectConfig(**kwargs)  # type: ignore[arg-type]

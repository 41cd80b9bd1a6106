"""Run files (autorl.reproduce._runs): round trip, resume, and the key that says a run is stale."""

from __future__ import annotations

import math
from pathlib import Path

from autorl import reproduce as rp
from autorl.reproduce import parse_reproduce_spec, plan_reproduction
from tests.reproduce.reproduce_helpers import fake_run, spec_body


def test_run_files_round_trip_and_resume(tmp_path: Path) -> None:
    run = fake_run("fixed", 1, (-1.0, float("nan")), key="abc")
    path = rp.write_run(tmp_path, run)
    assert path == tmp_path / "runs" / "fixed-seed1.json"
    back = rp.read_run(tmp_path, "fixed", 1, run_key="abc")
    assert back is not None and back.per_seed[0] == -1.0 and math.isnan(back.per_seed[1])  # NaN ↔ null
    assert rp.read_run(tmp_path, "fixed", 1, run_key="other") is None  # stale: settings changed
    (tmp_path / "runs" / "baseline-seed0.json").write_text("{ truncated")
    done, todo = rp.pending_runs(tmp_path, {("fixed", 1): "abc", ("baseline", 0): "k", ("fixed", 0): "k"})
    assert list(done) == [("fixed", 1)]
    assert todo == [("baseline", 0), ("fixed", 0)]


def test_run_key_tracks_what_determines_a_run() -> None:
    spec = parse_reproduce_spec(spec_body())
    plan = plan_reproduction(spec, "smoke")
    k = rp.run_key(plan, "fixed", 0, dataset_fingerprint="a", subset_key="b")
    assert k == rp.run_key(plan, "fixed", 0, dataset_fingerprint="a", subset_key="b")
    assert k != rp.run_key(plan, "fixed", 1, dataset_fingerprint="a", subset_key="b")
    assert k != rp.run_key(plan, "fixed", 0, dataset_fingerprint="z", subset_key="b")
    assert k != rp.run_key(plan, "fixed", 0, dataset_fingerprint="a", subset_key="z")
    # the coupled baseline never sees D′, so a new distillation does not rerun it
    kb = rp.run_key(plan, "baseline", 0, dataset_fingerprint="a", subset_key="b")
    assert kb == rp.run_key(plan, "baseline", 0, dataset_fingerprint="a", subset_key="z")
    longer = plan_reproduction(
        parse_reproduce_spec(
            spec_body(
                scales={"smoke": {"total_steps": 800, "window_scale": 0.004, "dataset": {"collect": {"episodes": 20}}}}
            )
        ),
        "smoke",
    )
    assert k != rp.run_key(longer, "fixed", 0, dataset_fingerprint="a", subset_key="b")

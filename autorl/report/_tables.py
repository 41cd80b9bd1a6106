"""The reproduction's tables: ``results.csv`` and ``results.md`` rendered from ``results.json``.

Both renderings are pure functions of the ``results.json`` document that
:class:`~autorl.reproduce.ReproduceResult` builds, so a table can be re-rendered from a
committed results file without rerunning anything.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from autorl._fs import atomic_write_text
from autorl.reproduce import MANN_WHITNEY_SCOPE, WELCH_SCOPE, ReproduceResult

__all__ = ["results_csv", "results_markdown", "write_results_tables"]

_CSV_COLUMNS = (
    "name",
    "label",
    "reward_mean",
    "reward_std",
    "reward_std_train",
    "change_vs_baseline_pct",
    "std_change_vs_baseline_pct",
    "stability_change_pct",
    "success_rate",
    "cvae_steps",
    "cvae_seconds",
    "final_recon_loss",
    "recon_tail_loss",
    "iqm",
    "ci95_lo",
    "ci95_hi",
    "test",
    "p_value",
    "detectable_difference",
    "detectable_difference_pct",
    "speedup_vs_conservative",
    "window",
    "window_paper",
    "delta",
    "cvae_reused",
)


def results_csv(doc: Mapping[str, Any]) -> str:
    """The CSV table of a ``results.json`` document (what ``results.csv`` holds)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(_CSV_COLUMNS), lineterminator="\n")
    w.writeheader()
    for c in doc["configurations"]:
        test = c.get("test") or {}
        row = {k: c.get(k) for k in _CSV_COLUMNS if k in c}
        row["ci95_lo"], row["ci95_hi"] = (c["ci95"] or [None, None])[:2]
        row["test"] = test.get("name")
        row["p_value"] = test.get("p_value")
        row["detectable_difference"] = test.get("detectable_difference")
        row["detectable_difference_pct"] = test.get("detectable_difference_pct")
        row["cvae_reused"] = ";".join(str(bool(x)).lower() for x in c["cvae_reused"])
        w.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return buf.getvalue()


def _f(x: float | None, fmt: str = ".3f", signed: bool = False) -> str:
    if x is None:
        return "–"
    return format(x, ("+" if signed else "") + fmt)


def _p(p: float | None) -> str:
    """``=0.013`` or ``<0.001`` (a p-value is never printed as 0)."""
    if p is None:
        return "=–"
    return "<0.001" if p < 0.001 else f"={p:.3f}"


def _tail(doc: Mapping[str, Any]) -> str:
    n = (doc.get("correlations") or {}).get("recon_tail_steps")
    return f" (last {n} steps)" if n else ""


def _recon(c: Mapping[str, Any]) -> float | None:
    """The comparable final loss (same tail for every run) where results have it, else the registry's."""
    tail = c.get("recon_tail_loss")
    return c.get("final_recon_loss") if tail is None else tail


def _rule(protocol: Mapping[str, Any]) -> str:
    return " (proportional: the paper's W / T)" if protocol.get("window_rule") == "proportional" else ""


def results_markdown(doc: Mapping[str, Any]) -> str:
    """The Markdown table of a ``results.json`` document (what ``results.md`` holds)."""
    p = doc["protocol"]
    ev = p["evaluation"]
    n = doc["train_seeds"]
    lines = [
        f"# {doc['task']} — {doc['scale']} scale ({n} training seed{'s' if n != 1 else ''})",
        "",
        f"T = {p['total_steps']} steps: baseline warm-up {p['baseline_warmup_steps']}, policy {p['policy_steps']} "
        f"steps for every configuration; W × {p['window_scale']:g}{_rule(p)}; {p['adaptive_cap']}; evaluation "
        f"{ev['n_seeds']} seeds × {ev['n_episodes']} episodes (seeds from {ev['seed']}).",
        f"Data: {doc['dataset'].get('episodes')} {doc['dataset'].get('behaviour_policy')} episodes "
        f"({doc['dataset'].get('transitions')} transitions); D′: {doc['distilled'].get('episodes')} episodes "
        f"(α = {doc['distilled'].get('alpha')}, K = {doc['distilled'].get('k')}).",
        "",
        "| configuration | W used | reward (mean ± std) | Δ vs baseline | Δ std | success | CVAE steps | "
        f"CVAE s | final recon{_tail(doc)} | IQM | 95% CI | test vs baseline (p) | detectable Δ (80% power) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in doc["configurations"]:
        test = c.get("test")
        t = "–" if not test else f"{'Welch t' if test['name'] == 'welch_t' else 'M-W U'} p{_p(test['p_value'])}"
        mde = (test or {}).get("detectable_difference")
        mde_pct = (test or {}).get("detectable_difference_pct")
        detect = "–" if mde is None else f"{mde:.3f}" + ("" if mde_pct is None else f" ({mde_pct:.0f}%)")
        ci = c.get("ci95") or [None, None]
        reused = " (reused)" if c["cvae_reused"] and all(c["cvae_reused"]) else ""
        lines.append(
            f"| {c['name']} | {c['window'] if c['window'] is not None else '–'} "
            f"| {_f(c['reward_mean'])} ± {_f(c['reward_std'])} "
            f"| {_f(c['change_vs_baseline_pct'], '.2f', True)}% | {_f(c['std_change_vs_baseline_pct'], '.1f', True)}% "
            f"| {_f(c['success_rate'], '.2f')} | {c['cvae_steps']:.0f}{reused} | {_f(c['cvae_seconds'], '.1f')} "
            f"| {_f(_recon(c), '.4f')} | {_f(c['iqm'])} | [{_f(ci[0])}, {_f(ci[1])}] | {t} | {detect} |"
        )
    speed = [
        f"{c['name']} {c['speedup_vs_conservative']:.2f}×"
        for c in doc["configurations"]
        if c.get("speedup_vs_conservative") is not None and c["name"] != p["conservative"]
    ]
    lines += [
        "",
        "Δ std > 0 means a higher std than the baseline (less stable). Baseline CVAE steps are its coupled "
        "warm-up on D_full (its reconstruction loss is not reported by d3rlpy's PLAS).",
    ]
    if speed:
        lines.append(f"CVAE-step speed-up vs {p['conservative']}: {', '.join(speed)}.")
    if n == 1:
        lines.append(f"Tests: {MANN_WHITNEY_SCOPE}.")
    else:
        lines.append(
            f"Tests: Welch's t, {WELCH_SCOPE}. Detectable Δ: the smallest true difference from the baseline "
            f"that this design (N = {n} per arm, the observed spreads) detects with 80% power at α = 0.05; a "
            "'not significant' row cannot rule out smaller differences."
        )
    art, res = doc.get("cvae_artifacts", {}), doc.get("resume", {})
    lines.append(
        f"CVAE artifacts: {art.get('trained', 0)} trained, {art.get('reused', 0)} reused from the registry; runs: "
        f"{res.get('resumed_runs', 0)} resumed from their files, {res.get('new_runs', 0)} run now"
        + (f", {len(res['failed'])} failed" if res.get("failed") else "")
        + "."
    )
    cor = doc.get("correlations") or {}
    if cor.get("recon_vs_reward"):
        rv, sv = cor["recon_vs_reward"], cor.get("cvae_steps_vs_reward") or {}
        lines.append(
            f"Spearman over the {cor['n_runs']} decoupled runs: final recon loss vs reward ρ = {rv['rho']:+.2f} "
            f"(p = {rv['p_value']:.3g}; negative: lower loss, higher reward)"
            + (f"; CVAE steps vs reward ρ = {sv['rho']:+.2f} (p = {sv['p_value']:.3g})" if sv else "")
            + "."
        )
    seeds = max((len(c["per_train_seed"]) for c in doc["configurations"]), default=0)
    if seeds:
        head = " | ".join(f"seed {i}" for i in range(seeds))
        lines += [
            "",
            "Per training seed (mean reward of each seed's policy; CVAE steps and stop reason):",
            "",
            f"| configuration | {head} | std over seeds | 95% t-interval over seeds | CVAE steps per seed |",
            "|---|" + "---|" * seeds + "---|---|---|",
        ]
        for c in doc["configurations"]:
            vals = [_f(v) for v in c["per_train_seed"]] + ["–"] * (seeds - len(c["per_train_seed"]))
            ci_t = c.get("ci95_train")
            steps = ", ".join(
                f"{n} ({why})" for n, why in zip(c["cvae_steps_per_seed"], c["cvae_stop_reasons"], strict=False)
            )
            lines.append(
                f"| {c['name']} | {' | '.join(vals)} | {_f(c.get('reward_std_train'))} "
                f"| {'–' if not ci_t else f'[{_f(ci_t[0])}, {_f(ci_t[1])}]'} | {steps} |"
            )
    lines += _cost_lines(doc)
    if doc.get("command"):
        lines += ["", f"Command: `{doc['command']}`"]
    return "\n".join(lines) + "\n"


def _cost_lines(doc: Mapping[str, Any]) -> list[str]:
    """Wall seconds per stage and per run (what the next budget is planned from)."""
    confs = [c for c in doc["configurations"] if c.get("wall_seconds")]
    if not confs:
        return []
    lines = [
        "",
        "Wall time per run (mean over training seeds; runs in parallel share the cores):",
        "",
        "| configuration | CVAE s | policy s | eval s | run s |",
        "|---|---|---|---|---|",
    ]
    for c in confs:
        lines.append(
            f"| {c['name']} | {_f(c['cvae_seconds'], '.0f')} | {_f(c.get('policy_seconds'), '.0f')} "
            f"| {_f(c.get('eval_seconds'), '.1f')} | {_f(c['wall_seconds'], '.0f')} |"
        )
    st = doc.get("stage_seconds") or {}
    comp = doc.get("compute") or {}
    parts = []
    if "dataset_seconds" in st:
        parts.append(
            f"D_full {st['dataset_seconds']:.0f} s ({'collected' if st.get('dataset_collected') else 'loaded'})"
        )
    if "distill_seconds" in st:
        parts.append(
            f"distillation {st['distill_seconds']:.1f} s ({'cached' if st.get('distill_cached') else 'computed'})"
        )
    if "k_sweep_seconds" in st:
        parts.append(f"K sweep {st['k_sweep_seconds']:.0f} s")
    if comp.get("runs_wall_seconds"):
        parts.append(f"runs {comp['runs_wall_seconds']:.0f} s summed")
    if doc.get("seconds"):
        parts.append(f"this call {doc['seconds']:.0f} s end to end")
    if parts:
        lines += ["", "Stages: " + "; ".join(parts) + "."]
    return lines


def write_results_tables(result: ReproduceResult) -> dict[str, Path]:
    """Write ``results.csv`` and ``results.md`` (next to ``results.json``) atomically into ``result.out_dir``."""
    doc = result.to_dict()
    out = result.out_dir
    paths = {"csv": out / "results.csv", "markdown": out / "results.md"}
    atomic_write_text(paths["csv"], results_csv(doc))
    atomic_write_text(paths["markdown"], results_markdown(doc))
    return paths

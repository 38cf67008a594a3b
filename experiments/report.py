"""Writes ``docs/RESULTS.md`` from the comparison CSVs (``experiments/compare.py``) and Fig. 14.

Reads ``<compare>/meta.json``, ``table5_*.csv``, ``final_*.csv``, ``target_*.csv``, the piece
metadata in ``runs/<task>/<method>.json`` (device, wall time; a pooled study's from its
sources, ``experiments/pool.py``) and ``<fig14>/fig14.md``; writes
the tables, links the figures, states the budget, the command and the device, and checks the
issue's target (HVAT-SAC <= 0.6x SAC's env steps at every threshold, CIs apart at the two
hardest) only from what was measured. A tiny budget is labelled as a smoke test whose numbers
say nothing about the paper's claim.

Usage:
``python -m experiments report [--compare DIR[,DIR...]] [--fig14 DIR] [--out docs/RESULTS.md]``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.compare import hvat_method, sac_baseline  # noqa: E402

THRESHOLDS = ("0.25", "0.5", "0.75", "0.9")


def _read(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def _num(v: str) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _ci(point: str, lo: str, hi: str, digits: int = 0) -> str:
    p, a, b = _num(point), _num(lo), _num(hi)
    if not math.isfinite(p):
        return "not reached"
    f = (lambda v: "inf" if not math.isfinite(v) else f"{v:.{digits}f}")
    return f"{f(p)} [{f(a)}, {f(b)}]"


def _point(v: str) -> str:
    """An IQM step count without its interval ("not reached" when infinite)."""
    x = _num(v)
    return f"{x:.0f}" if math.isfinite(x) else "not reached"


def _rel(path: Path, out: Path) -> str:
    return os.path.relpath(path, out.parent)


def _by_method(rows: list[dict]) -> dict[str, dict]:
    """Table 5 rows as ``{method: {threshold (str of float): row}}``, in file order."""
    by: dict[str, dict] = {}
    for r in rows:
        by.setdefault(r["method"], {})[str(_num(r["threshold"]))] = r
    return by


def _table5(rows: list[dict], key: str, digits: int) -> list[str]:
    by = _by_method(rows)
    md = ["| method | " + " | ".join(f"score {t}" for t in THRESHOLDS) + " |",
          "|---|" + "---|" * len(THRESHOLDS)]
    for m, rr in by.items():
        cells = []
        for t in THRESHOLDS:
            r = rr.get(str(float(t)))
            cells.append("" if r is None else
                         _ci(r[f"{key}_iqm"], r[f"{key}_lo"], r[f"{key}_hi"], digits)
                         + f" ({_num(r['reached']):.0%} of seeds)")
        md.append(f"| {m} | " + " | ".join(cells) + " |")
    return md


def verdict(h: dict | None, b: dict | None) -> str:
    """HVAT-SAC (``h``) against a baseline (``b``) at one threshold, from their CI rows."""
    if h is None or b is None:
        return ""
    hp, bp = _num(h["steps_iqm"]), _num(b["steps_iqm"])
    if not math.isfinite(hp) and not math.isfinite(bp):
        return "neither"
    if _num(h["steps_hi"]) < _num(b["steps_lo"]):
        return "faster"
    if _num(b["steps_hi"]) < _num(h["steps_lo"]):
        return "slower"
    return "tie"


def claims(task: str, rows: list[dict]) -> list[str]:
    """Markdown table: HVAT-SAC vs every other method at each threshold (see ``verdict``)."""
    by = _by_method(rows)
    hv = hvat_method(by)  # the same HVAT-SAC method as the target table's
    if hv is None:
        return []
    name = "HVAT-SAC" if hv == "hvat_sac" else f"HVAT-SAC (`{hv}`)"
    md = [f"Task `{task}`, {name} against:", "",
          "| baseline | " + " | ".join(f"score {t}" for t in THRESHOLDS) + " |",
          "|---|" + "---|" * len(THRESHOLDS)]
    for m, rr in by.items():
        if m == hv:
            continue
        md.append(f"| {m} | " + " | ".join(
            verdict(by[hv].get(str(float(t))), rr.get(str(float(t))))
            for t in THRESHOLDS) + " |")
    return md + [""]


def _ratio_cell(h: dict | None, b: dict | None) -> tuple[str, str, float]:
    """One overview cell, HVAT variant ``h`` over SAC ``b`` at one threshold: (text, verdict,
    ratio). The ratio is of the two IQM first-crossing steps; **bold** = faster with the CIs
    apart, "(slower)" = slower with the CIs apart; "HVAT never" / "SAC never" / "neither"
    where an IQM is infinite (its ratio is then inf / 0 / nan)."""
    if h is None or b is None:
        return "", "", float("nan")
    v = verdict(h, b)
    hp, bp = _num(h["steps_iqm"]), _num(b["steps_iqm"])
    if not math.isfinite(hp) and not math.isfinite(bp):
        return "neither", v, float("nan")
    if not math.isfinite(hp):
        return "HVAT never", v, float("inf")
    if not math.isfinite(bp):
        return "**SAC never**" if v == "faster" else "SAC never", v, 0.0
    ratio = hp / bp
    text = f"{ratio:.2f}"
    return (f"**{text}**" if v == "faster" else f"{text} (slower)" if v == "slower"
            else text), v, ratio


def _final_cell(h: dict | None, b: dict | None) -> str:
    """Final normalised IQMs "h vs b", marked where their 95 % CIs are apart."""
    if h is None or b is None:
        return ""
    text = f"{_num(h['normalized_iqm']):.3f} vs {_num(b['normalized_iqm']):.3f}"
    if _num(h["normalized_lo"]) > _num(b["normalized_hi"]):
        return f"**{text}, higher**"
    if _num(b["normalized_lo"]) > _num(h["normalized_hi"]):
        return f"{text}, lower"
    return text


def _piece_id(compare: Path, task: str, method: str) -> tuple | None:
    """Which training a study's piece came from: (run folder, wall time) from its
    ``runs/<task>/<method>.json`` (a copied piece keeps both); for a pooled study the tuple of
    its sources' ids; None where neither is known."""
    path = compare / "runs" / task / f"{method}.json"
    if not path.exists():
        meta = compare / "meta.json"
        sources = json.loads(meta.read_text()).get("sources") if meta.exists() else None
        ids = tuple(_piece_id(compare / s["study"], task, method) for s in sources or [])
        return ids if ids and None not in ids else None
    d = json.loads(path.read_text())
    return d.get("run_dir"), d.get("wall_s")


def overview(compares: list[Path]) -> list[str]:
    """The "at a glance" section of a many-study ``RESULTS.md``: one row per (study, task,
    HVAT-SAC variant) against the study's plain SAC (or the ``sac_<suffix>`` run that shares
    the variant's ``_<suffix>`` setting, ``compare.sac_baseline``), computed from each study's
    ``table5_<task>.csv`` and ``final_<task>.csv`` only (no number typed by hand), and counts
    of how often the issue's target held (ratio <= 0.6 at every threshold, faster with the CIs
    apart at the two hardest) and of the verdicts at the hardest threshold."""
    md = ["## At a glance: every HVAT-SAC variant against SAC", "",
          "Generated from the Table 5 and final-score CSVs of the studies below. Each cell is "
          "HVAT-SAC's IQM env steps to first reach the score divided by SAC's in the same "
          "study (< 1: HVAT-SAC faster); **bold** = faster with the 95 % CIs apart, "
          "\"(slower)\" = slower with the CIs apart, plain = the CIs overlap. Final = "
          "normalised IQM at the end of the budget, HVAT-SAC vs SAC. The variants' settings "
          "are in each study's section and notes.", "",
          "| study | task | HVAT-SAC variant | " + " | ".join(THRESHOLDS)
          + " | final | target met |", "|---|---|---|" + "---|" * len(THRESHOLDS) + "---|---|"]
    met = total = repeats = 0
    hard: dict[str, int] = {}
    seen: set = set()
    for i, c in enumerate(compares):
        meta = json.loads((c / "meta.json").read_text())
        for task in meta.get("tasks", []):
            by = _by_method(_read(c / f"table5_{task}.csv"))
            fin = {r["method"]: r for r in _read(c / f"final_{task}.csv")}
            for m in (m for m in by if m.startswith("hvat_sac")):
                base = sac_baseline(m, by)
                if base not in by:
                    continue
                runs = (_piece_id(c, task, m), _piece_id(c, task, base))
                if None not in runs and runs in seen:  # pieces copied from an earlier study
                    repeats += 1
                    continue
                seen.add(runs)
                cells = [_ratio_cell(by[m].get(str(float(t))), by[base].get(str(float(t))))
                         for t in THRESHOLDS]
                ok = (all(math.isfinite(r) and r <= 0.6 for _, _, r in cells)
                      and all(v == "faster" for _, v, _ in cells[-2:]))
                tiny = meta.get("budget") == "tiny"  # a smoke test: counts for nothing
                if not tiny:
                    met += ok
                    total += 1
                    hard[cells[-1][1]] = hard.get(cells[-1][1], 0) + 1
                label = f"`{c.name}`" + (" (tiny smoke budget)" if tiny else "")
                final = "" if tiny else _final_cell(fin.get(m), fin.get(base))
                target = "n/a" if tiny else "**yes**" if ok else "no"
                against = "" if base == "sac" else f" (vs `{base}`)"
                md.append(f"| {i + 1}. {label} | {task} | `{m}`{against} | "
                          + " | ".join(t for t, _, _ in cells) + f" | {final} | {target} |")
    counts = ", ".join(f"{k} in {v}" for k, v in sorted(hard.items()) if k)
    md += ["", f"The issue's target is met in **{met} of {total}** rows. At score 0.9 "
           f"HVAT-SAC against SAC is: {counts} (faster / slower = CIs apart; tie = they "
           "overlap; neither = neither IQM reached it). "
           f"{repeats} more rows would repeat a pair of runs already listed (pieces a later "
           "study copied) and are left out; pooled rows still reuse the runs of their "
           "per-goal-set rows, so the rows are not independent trials.", ""]
    return md


def build_many(compares: list[Path], fig14: Path, out: Path,
               headline: Path | None = None) -> str:
    """One ``RESULTS.md`` for several studies (each a ``compare.py --out`` folder), in order;
    Figs. 13-14 once, after the last. ``headline``: a hand-written Markdown file (the
    verdict in plain words, ``docs/RESULTS_HEADLINE.md``) placed after the title, before the
    study list and the generated tables it summarises; it must exist when given."""
    if headline is not None and not headline.exists():
        raise FileNotFoundError(f"headline file {headline} does not exist")
    head = headline.read_text().strip() + "\n\n" if headline is not None else ""
    if len(compares) == 1:
        return build(compares[0], fig14, out)
    parts = []
    for i, c in enumerate(compares):
        text = build(c, fig14 if i == len(compares) - 1 else out / "_none", out, write=False)
        body = text.split("\n", 1)[1]
        parts.append(f"# Study {i + 1} of {len(compares)}: `{c.name}`\n" + body)
    md = ("# dexjax results: the comparison of Section 3.3 (Fig. 12, Table 5, Figs. 13-14)\n\n"
          + head + "".join(f"{i + 1}. `{_rel(c, out)}`\n" for i, c in enumerate(compares)) + "\n"
          + "\n".join(overview(compares)) + "\n---\n\n"
          + "\n---\n\n".join(parts))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    return md


def build(compare: Path, fig14: Path, out: Path, write: bool = True) -> str:
    meta = json.loads((compare / "meta.json").read_text()) if (compare / "meta.json").exists() \
        else {}
    budget = meta.get("budget", "?")
    sources = meta.get("sources", [])  # a pooled study (experiments/pool.py)
    dirs = [compare / s["study"] for s in sources] or [compare]
    pieces = [json.loads(p.read_text()) for d in dirs for p in sorted(d.glob("runs/*/*.json"))]
    if sources:  # only the pooled methods' pieces
        pieces = [p for p in pieces if p.get("method") in meta.get("methods", [])]
    devices = sorted({p.get("device", "?") for p in pieces})
    command = meta.get("command") or ("python -m experiments compare "
                                      + shlex.join(meta.get("argv", [])))
    md = ["# dexjax results: the comparison of Section 3.3 (Fig. 12, Table 5, Figs. 13-14)", "",
          "_Generated by `python -m experiments report` from the CSVs under "
          f"`{_rel(compare, out)}`; do not edit by hand._", ""]
    if budget == "tiny":
        md += ["> **Tiny smoke budget.** This run only checks that the pipeline works end to "
               "end (training, oracle, normalisation, statistics, figures). With 2 seeds, "
               f"{meta.get('env_steps')} env steps, 25-step episodes and 16-unit networks its "
               "numbers say **nothing** about the paper's claim, in either direction. The real "
               "study is the `--gpu-sized` one described in `experiments/compare.py`; it has "
               "not been run yet.", ""]
    md += ["## How this was produced", "",
           f"- Command: `{command}` then `python -m experiments report`",
           *([f"- Pooled over {len(sources)} goal sets (root seeds "
              f"{', '.join(str(s['seed']) for s in sources)}; {meta.get('seeds_per_goal_set')} "
              "seeds each), the goal sets as bootstrap strata, each run normalised against its "
              "own study's oracle: " + "; ".join(
                  f"`{Path(s['study']).name}` (oracle {s['oracle_return']:.2f}, random "
                  f"{s['random_return']:.2f})" for s in sources)
              + ". Raw returns are not pooled (n/a)."] if sources else []),
           *([f"- **Held crossings**: a level counts as reached at the first of "
              f"{meta['hold']} consecutive evaluations at or above it (`pool --hold "
              f"{meta['hold']}`), a stricter reading than the paper's first touch; the step "
              "columns and the target check below use it."] if meta.get("hold", 1) > 1 else []),
           *([f"- **Evaluations at env steps <= {meta['after']} do not count** (`pool --after "
              f"{meta['after']}`: the warm-up, when no update has run): a level counts as "
              "reached at the first evaluation after that, a supplementary reading; the step "
              "columns and the target check below use it."]
             if meta.get("after") is not None else []),
           *([f"- The random-policy returns of one study's pieces were allowed to differ by "
              f"{meta['random_rtol']:.1%} (`pool --random-rtol {meta['random_rtol']:g}`: pieces "
              "from different programs or cards; the same root seed); each run is normalised "
              "with its own piece's random return."]
             if meta.get("random_rtol", 1e-3) != 1e-3 else []),
           f"- Budget `{budget}`: {meta.get('seeds')} seeds per method, "
           f"{meta.get('env_steps')} env steps per method and seed, evaluation every "
           f"{meta.get('eval_interval')} env steps (deterministic policy, fixed goals shared by "
           "all methods).",
           f"- Device(s): {', '.join(devices) or '?'}; wall time per piece (incl. compile): "
           + ", ".join(f"{p['task']}/{p['method']} {p['wall_s']:.0f} s" for p in pieces), "",
           "Normalised score = (return - random) / (oracle - random): 0 is the uniform random "
           "policy, 1 is iLQR-MPC on the true MJX dynamics on the same evaluation episodes "
           "(`experiments/oracle.py`). Intervals are 95 % stratified-bootstrap CIs of the IQM "
           "over seeds (rliable); \"not reached\" means the IQM of the first-crossing step is "
           "infinite (too many seeds never reached the level); the percentage is the share of "
           "seeds that did. Episodes = env steps / episode length, per seed.", ""]
    for task in meta.get("tasks", []):
        fin = _read(compare / f"final_{task}.csv")
        tab = _read(compare / f"table5_{task}.csv")
        if not tab:
            continue
        md += [f"## Task `{task}`", ""]
        if fin and math.isfinite(_num(fin[0]["oracle_return"])):
            md += [f"Oracle return {_num(fin[0]['oracle_return']):.2f}, random return "
                   f"{_num(fin[0]['random_return']):.2f} (sum of rewards over one evaluation "
                   "episode).", ""]
        png = compare / f"fig12_{task}.png"
        if png.exists():
            md += [f"![Fig. 12 equivalent, {task}]({_rel(png, out)})", ""]
        md += ["### Env steps to first reach each normalised score (Table 5)", ""]
        md += _table5(tab, "steps", 0) + [""]
        md += ["### Episodes to first reach each normalised score", ""]
        md += _table5(tab, "episodes", 1) + [""]
        raws = {r["threshold"]: _num(r["raw_return_at_threshold"]) for r in tab}
        if all(math.isfinite(v) for v in raws.values()):
            md += ["Raw return at each threshold: " + ", ".join(
                f"{_num(t):g} -> {v:.2f}" for t, v in raws.items()) + ".", ""]
        md += ["### Final evaluation", "", "| method | raw return | normalised score |",
               "|---|---|---|"]
        md += [f"| {r['method']} | "
               + (_ci(r['return_iqm'], r['return_lo'], r['return_hi'], 2)
                  if math.isfinite(_num(r["return_iqm"])) or not sources else "n/a")
               + f" | {_ci(r['normalized_iqm'], r['normalized_lo'], r['normalized_hi'], 3)} |"
               for r in fin] + [""]
        tgt = _read(compare / f"target_{task}.csv")
        if tgt:
            hv = tgt[0].get("hvat_method") or "hvat_sac"
            base = tgt[0].get("sac_method") or "sac"
            md += ["### The issue's target on this task", "",
                   *([f"HVAT-SAC here is `{hv}`.", ""] if hv != "hvat_sac" else []),
                   *([f"SAC here is `{base}` (the same setting as `{hv}`).", ""]
                     if base != "sac" else []),
                   "| threshold | HVAT-SAC steps | SAC steps | ratio (target <= 0.6) | "
                   "CIs non-overlapping |", "|---|---|---|---|---|"]
            for r in tgt:
                ratio = _num(r["ratio"])
                md.append(f"| {r['threshold']} | {_point(r['hvat_sac_steps'])} | "
                          f"{_point(r['sac_steps'])} | "
                          f"{'n/a' if not math.isfinite(ratio) else f'{ratio:.2f}'} | "
                          f"{r['ci_non_overlapping']} |")
            ok = all(r["ratio_ok"] == "True" for r in tgt) and all(
                r["ci_non_overlapping"] == "True" for r in tgt[-2:])
            md += ["", f"Target met at this budget: **{'yes' if ok else 'no'}**"
                   + (" (meaningless at the tiny budget)." if budget == "tiny" else "."), ""]
        abl = _read(compare / f"table5_ablation_{task}.csv")
        if abl:
            md += ["### Ablations (HVAT off = plain SAC, GAN off = chi 0, confidence weighting "
                   "off)", ""]
            png = compare / f"ablation_{task}.png"
            if png.exists():
                md += [f"![ablations, {task}]({_rel(png, out)})", ""]
            md += _table5(abl, "steps", 0) + [""]
            afin = _read(compare / f"final_ablation_{task}.csv")
            md += ["| variant | final raw return | final normalised |", "|---|---|---|"]
            md += [f"| {r['method']} | {_ci(r['return_iqm'], r['return_lo'], r['return_hi'], 2)}"
                   f" | {_ci(r['normalized_iqm'], r['normalized_lo'], r['normalized_hi'], 3)} |"
                   for r in afin] + [""]
    f14 = fig14 / "fig14.md"
    if f14.exists():
        body = f14.read_text().split("\n", 1)[1]
        md += ["## Figs. 13-14: pointer turning", ""]
        if (fig14 / "fig14_pointer.png").exists():
            md += [f"![Fig. 14 equivalent]({_rel(fig14 / 'fig14_pointer.png', out)})", ""]
        if (fig14 / "fig13_pointer.gif").exists():
            md += [f"![Fig. 13 equivalent]({_rel(fig14 / 'fig13_pointer.gif', out)})", ""]
        md += [body.strip(), ""]
    md += ["## Which of the paper's claims held", ""]
    if budget == "tiny":
        md += ["None were tested: the tiny budget cannot support or refute the claim that "
               "HVAT-SAC needs fewer samples than SAC, PPO, DDPG, PG and A2C (Fig. 12, "
               "Table 5), nor the ablation effects. Run the `--gpu-sized` study.", ""]
    else:
        md += ["Computed from the Table 5 CSVs: for each baseline and threshold, HVAT-SAC is "
               "**faster** / **slower** only where the two 95 % CIs of the first-crossing "
               "step do not overlap; otherwise the budget cannot tell them apart (\"tie\"). "
               "\"neither\" = neither method's IQM reached the level.", ""]
        for task in meta.get("tasks", []):
            md += claims(task, _read(compare / f"table5_{task}.csv"))
    notes = compare / "notes.md"
    if notes.exists():
        md += ["## Notes on this run (written by hand)", "", notes.read_text().strip(), ""]
    text = "\n".join(md) + "\n"
    if write:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
    return text


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--compare", default=str(ROOT / "experiments" / "results" / "compare"),
                   help="a compare.py output folder, or a comma list of them (one section each)")
    p.add_argument("--fig14", default=str(ROOT / "experiments" / "results" / "fig14"))
    p.add_argument("--out", default=str(ROOT / "docs" / "RESULTS.md"))
    p.add_argument("--headline", default=str(ROOT / "docs" / "RESULTS_HEADLINE.md"),
                   help="hand-written verdict placed above the generated tables of a "
                        "many-study report ('' for none)")
    a = p.parse_args(argv)
    compares = [Path(c) for c in a.compare.split(",") if c]
    missing = [str(c) for c in compares if not (c / "meta.json").exists()]
    if missing:
        p.error(f"not a study folder (no meta.json): {', '.join(missing)}")
    text = build_many(compares, Path(a.fig14), Path(a.out),
                      Path(a.headline) if a.headline else None)
    print(f"wrote {a.out} ({len(text.splitlines())} lines)")
    return text


if __name__ == "__main__":
    main()

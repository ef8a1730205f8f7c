"""`ecoramp report RUN_DIR... [--out FILE.md]`: the paper's Table II / III from run directories.

For each scenario, the layout of the paper's tables (Mobility mph and Fuel mpg; Overall /
Mainline / Ramp; Optimal Control / Ramp Metering / No Control, plus ALINEA and the in-process
controller when present), our figures (mean ± 95 % CI across seeds, Student t) beside the
paper's, and the paper's headline gains beside ours. The paper's numbers are read from the
package's copy `sim_harness/reference/paper_results.json` (so the project works without
../shared).

A RUN_DIR is a run directory (with summary.json) or any folder holding run directories (a study
output, `runs/`); it is searched recursively. Skipped, with a note: interrupted runs
(run.partial), runs with impaired communication (the paper's tables assume none: see
`ecoramp study`), and a second run of the same scenario, strategy, seed and duration.
"""

from __future__ import annotations

import argparse
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from messages.errors import UserError

from .study import mean_ci

PAPER_SCENARIOS = {"scenario1": "Table II", "scenario2": "Table III"}
PAPER_DURATION_S = 1200.0  # s: two 600 s phases (Table I)
GROUPS = (("overall", "Overall"), ("mainline", "Mainline"), ("ramp", "Ramp"))
ROWS = (  # strategy (and merge-order policy) -> row label, in the paper's order
    (("optimal_control", "optimal"), "Optimal Control"),
    (("optimal_control", "fcfs"), "Optimal Control (FCFS order)"),
    (("optimal_control_inproc", "optimal"), "Optimal Control (in-process, no Zenoh)"),
    (("optimal_control_inproc", "fcfs"), "Optimal Control (in-process, FCFS order)"),
    (("ramp_metering", ""), "Ramp Metering"),
    (("alinea", ""), "ALINEA"),
    (("no_control", ""), "No Control"),
)
PAPER_KEYS = {"optimal_control": "Optimal Control", "ramp_metering": "Ramp Metering", "no_control": "No Control"}


def paper_reference() -> dict[str, Any]:
    """The paper's Table II/III numbers and headline claims (package data)."""
    text = resources.files("sim_harness").joinpath("reference", "paper_results.json").read_text()
    return json.loads(text)


def gain_pct(ours: float | None, base: float | None) -> float | None:
    """The paper's "improved by X %" for mobility and "outperforms by X %" for mpg: 100 (ours / base - 1)."""
    if ours is None or base is None or not base or not math.isfinite(ours) or not math.isfinite(base):
        return None
    return 100.0 * (ours / base - 1.0)


def fuel_per_mile_saving_pct(mpg_ours: float | None, mpg_base: float | None) -> float | None:
    """Fuel saved per mile, 100 (1 - mpg_base / mpg_ours): what "fuel saving" means in litres."""
    if mpg_ours is None or mpg_base is None or not mpg_ours:
        return None
    return 100.0 * (1.0 - mpg_base / mpg_ours)


@dataclass
class Run:
    path: Path
    summary: dict
    scenario: str
    strategy: str
    policy: str
    seed: int
    duration_s: float


@dataclass
class Collected:
    runs: list[Run] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _impaired(summary: dict) -> bool:
    imp = summary.get("v2x", {}).get("impairment")
    if not imp:
        return False
    for link in imp.values():
        if (link.get("latency_s") or 0) > 0 or (link.get("jitter_s") or 0) > 0 or link.get("loss", "none") != "none":
            return True
    return False


DRILL_OPTIONS = ("kill_agent_at", "freeze_agent_at", "kill_rsu_at")  # optimal_control's robustness drills


def _drill(config: dict, summary: dict) -> bool:
    """A robustness drill (a killed or frozen agent, a killed RSU): not the paper's experiment.
    `config`: the run's config.toml (_config)."""
    rb = summary.get("robustness") or {}
    if rb.get("kills") or (rb.get("rsu_restarts") or 0) > 0:
        return True
    opts = _strategy_options(config)
    return any(isinstance(opts.get(k), (int, float)) and opts[k] >= 0 for k in DRILL_OPTIONS)


def _config(run_dir: Path) -> dict:
    """The run's config.toml ({} if unreadable)."""
    try:
        return tomllib.loads((run_dir / "config.toml").read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return {}


def _strategy_options(config: dict) -> dict:
    """The run's resolved strategy options, from its config.toml (_config)."""
    return config.get("strategy_options", {})


def _rsu_down(summary: dict) -> bool:
    """The RSU was down for part of the run (without a drill: it died)."""
    return ((summary.get("robustness") or {}).get("rsu_down_steps") or 0) > 0


def _policy(config: dict, summary: dict) -> str:
    if not summary.get("run", {}).get("strategy", "").startswith("optimal_control"):
        return ""
    pol = summary.get("control", {}).get("policy")
    if pol:
        return pol
    return _strategy_options(config).get("policy", "optimal")


def _demand_of(config: dict) -> str | None:
    """The run's scenario settings as config.toml resolved them ([scenario], phases scaled or not,
    without its description), as one comparable string; None when config.toml cannot be read."""
    sc = config.get("scenario")
    if not isinstance(sc, dict):
        return None
    return json.dumps({k: v for k, v in sc.items() if k != "description"}, sort_keys=True)


def collect(paths: list[str | Path]) -> Collected:
    """Finished, unimpaired runs under the given paths (one per scenario/strategy/seed/duration).

    Two runs of one scenario name and duration must have the same scenario settings and step (a
    changed copy of a scenario file, phases scaled in one and cut in the other, or another step
    length, is another experiment)."""
    found: list[Path] = []
    unfinished: list[Path] = []
    for p in paths:
        p = Path(p)
        if (p / "summary.json").is_file():
            found.append(p)
        elif (p / "config.toml").is_file():  # a run stopped before it wrote summary.json
            unfinished.append(p)
        elif p.is_dir():
            subs = sorted(s.parent for s in p.rglob("summary.json"))
            if not subs:
                raise UserError("RUN_DIR", "a run directory with summary.json, or a folder holding run directories", str(p))
            found.extend(subs)
        else:
            raise UserError("RUN_DIR", "a run directory with summary.json, or a folder holding run directories", str(p))
    col = Collected()
    seen: dict[tuple, Path] = {}
    demand: dict[tuple[str, str, float], tuple[object, Path]] = {}  # (what, scenario, duration) -> first value
    skipped = {"partial": [], "impaired": [], "drill": [], "rsu_down": [], "order_checks": [], "duplicate": [],
               "unreadable": [], "unfinished": unfinished}
    for d in dict.fromkeys(found):
        try:
            s = json.loads((d / "summary.json").read_text())
            r = s["run"]
            cfg = _config(d)
            run = Run(d, s, str(r["scenario"]), str(r["strategy"]), _policy(cfg, s), int(r["seed"]),
                      float(r["duration_s"]))
            s["metrics"]["overall"]  # noqa: B018 -- must exist
        except (OSError, ValueError, KeyError, TypeError):
            skipped["unreadable"].append(d)
            continue
        if r.get("partial") or r.get("error"):
            skipped["partial"].append(d)
            continue
        if _impaired(s):
            skipped["impaired"].append(d)
            continue
        if _drill(cfg, s):
            skipped["drill"].append(d)
            continue
        if _rsu_down(s):
            skipped["rsu_down"].append(d)
            continue
        if _strategy_options(cfg).get("order_checks", 0):
            skipped["order_checks"].append(d)
            continue
        # the step is part of the experiment too (a 0.05 s run is no seed of a 0.1 s one)
        step = r.get("step_s", cfg.get("run", {}).get("step_s"))
        for what, value in (("scenario settings", _demand_of(cfg)), ("step", step)):
            first = demand.setdefault((what, run.scenario, run.duration_s), (value, d)) if value is not None else None
            if first is not None and value != first[0]:
                raise UserError("RUN_DIR", f"runs of scenario {run.scenario!r} ({run.duration_s:g} s) with one set of "
                                "scenario settings and one step (config.toml [scenario], summary.json run.step_s; give "
                                "a changed copy of a scenario its own name)", f"{first[1]} and {d}, which differ ({what})")
        k = (run.scenario, run.strategy, run.policy, run.seed, run.duration_s)
        if k in seen:
            skipped["duplicate"].append(d)
            continue
        seen[k] = d
        col.runs.append(run)
    why = {"partial": "interrupted or failed (run.partial)", "impaired": "impaired communication (see ecoramp study)",
           "drill": "robustness drill (a killed or frozen agent, a killed RSU)",
           "rsu_down": "the RSU was down for part of the run (see summary.json robustness)",
           "order_checks": "merge orders checked for Gap_min (--opt order_checks; the paper's choice is by fuel alone)",
           "duplicate": "same scenario, strategy, seed and duration as another run", "unreadable": "unreadable summary.json",
           "unfinished": "no summary.json (stopped while it started, or its harness was killed)"}
    for k, ds in skipped.items():
        if ds:
            ex = ", ".join(str(x) for x in ds[:3]) + (f", ... ({len(ds)} in all)" if len(ds) > 3 else "")
            col.notes.append(f"skipped {len(ds)} run(s): {why[k]}: {ex}")
    if not col.runs:
        left = "; ".join(f"{len(ds)} skipped: {why[k]}" for k, ds in skipped.items() if ds)
        raise UserError("RUN_DIR", "at least one finished run the tables can use (ideal link, no drill, whole)",
                        ", ".join(str(p) for p in paths) + (f" ({left})" if left else ""))
    return col


def _stat(runs: list[Run], group: str, metric: str) -> tuple[float, float, float, int]:
    return mean_ci([r.summary["metrics"][group].get(metric) for r in runs])


def _cell(st: tuple[float, float, float, int]) -> str:
    m, lo, hi, n = st
    if n == 0:
        return "n/a"
    return f"{m:.2f}" if n == 1 or math.isnan(lo) else f"{m:.2f} ± {(hi - lo) / 2:.2f}"


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:+.1f} %"


def scenario_section(name: str, duration_s: float, runs: list[Run], paper: dict) -> tuple[list[str], dict]:
    """Markdown lines of one scenario's table (runs of one duration) and headline gains; and the means used."""
    ref = paper.get("results", {}).get(name, {})
    title = PAPER_SCENARIOS.get(name, "")
    seeds = sorted({r.seed for r in runs})
    L = [f"## {title + ': ' if title else ''}{name}, {duration_s:g} s (SUMO, this project"
         f"{' vs. the paper (VISSIM)' if ref else ''})", ""]
    L.append(f"Runs: {len(runs)}; seeds {', '.join(map(str, seeds))}. "
             "Ours: mean ± half-width of the 95 % CI across seeds (Student t; one seed: the value).")
    if duration_s != PAPER_DURATION_S:
        L.append(f"**Shortened runs** (the paper simulates {PAPER_DURATION_S:g} s): a short run gives congestion less "
                 "time to build and weighs the warm-up more; do not compare it with the paper's figures.")
    L.append("")
    hdr = "| Strategy | | Mobility (mph), ours | Mobility (mph), paper | Fuel (mpg), ours | Fuel (mpg), paper | n |"
    L += [hdr, "|---|---|---|---|---|---|---|"]
    means: dict[str, dict[str, dict[str, float | None]]] = {}
    for (strategy, policy), label in ROWS:
        rs = [r for r in runs if r.strategy == strategy and r.policy == policy]
        if not rs:
            continue
        # the in-process twin runs the same controllers (its trajectories equal the distributed run's)
        paper_key = "optimal_control" if strategy == "optimal_control_inproc" else strategy
        pref = ref.get(paper_key, {}) if policy in ("", "optimal") and paper_key in PAPER_KEYS else {}
        means[label] = {}
        for i, (g, gl) in enumerate(GROUPS):
            mob, fuel = _stat(rs, g, "mobility_mph"), _stat(rs, g, "fuel_mpg")
            means[label][g] = {"mobility_mph": mob[0] if mob[3] else None, "fuel_mpg": fuel[0] if fuel[3] else None}
            pm, pf = pref.get(g, {}).get("mobility_mph"), pref.get(g, {}).get("fuel_mpg")
            L.append(f"| {'**' + label + '**' if i == 0 else ''} | {gl} | {_cell(mob)} | "
                     f"{'-' if pm is None else f'{pm:.2f}'} | {_cell(fuel)} | {'-' if pf is None else f'{pf:.2f}'} | "
                     f"{mob[3] if i == 0 else ''} |")
    L.append("")
    oc = means.get("Optimal Control") or means.get("Optimal Control (in-process, no Zenoh)")
    oc_label = "Optimal Control" if "Optimal Control" in means else "Optimal Control (in-process, no Zenoh)"
    claims = paper.get("headline_claims", {}).get(name, {})
    if oc:
        L += [f"Headline gains of {oc_label} (overall; the paper's arithmetic: 100 (ours / baseline - 1)):", "",
              "| Gain | ours | paper | fuel per mile saved, ours | paper |", "|---|---|---|---|---|"]
        for base_label, key in (("Ramp Metering", "ramp_metering"), ("No Control", "no_control"), ("ALINEA", "alinea")):
            b = means.get(base_label)
            if b is None and not claims.get(f"mobility_gain_vs_{key}_pct"):
                continue
            o, bo = oc["overall"], (b or {}).get("overall", {})
            pref_o = ref.get("optimal_control", {}).get("overall", {})
            pref_b = ref.get(key, {}).get("overall", {})
            L.append(f"| Mobility vs {base_label} | {_pct(gain_pct(o['mobility_mph'], bo.get('mobility_mph')))} | "
                     f"{_pct(claims.get(f'mobility_gain_vs_{key}_pct'))} | | |")
            L.append(f"| Fuel (mpg) vs {base_label} | {_pct(gain_pct(o['fuel_mpg'], bo.get('fuel_mpg')))} | "
                     f"{_pct(claims.get(f'fuel_saving_vs_{key}_pct'))} | "
                     f"{_pct(fuel_per_mile_saving_pct(o['fuel_mpg'], bo.get('fuel_mpg')))} | "
                     f"{_pct(fuel_per_mile_saving_pct(pref_o.get('fuel_mpg'), pref_b.get('fuel_mpg')))} |")
        L += ["", "The paper's \"fuel saving\" is the relative mpg increase; the fuel actually saved per mile is "
              "100 (1 - mpg_baseline / mpg_ours), shown beside it.", ""]
    return L, means


def differences_section(sections: dict[str, dict], paper: dict) -> list[str]:
    """Where SUMO and VISSIM differ, with our no-control figures beside the paper's."""
    L = ["## Where SUMO and VISSIM differ (read this before comparing numbers)", ""]
    facts = []
    for name, means in sections.items():
        nc = means.get("No Control", {}).get("overall", {}).get("mobility_mph")
        pnc = paper.get("results", {}).get(name, {}).get("no_control", {}).get("overall", {}).get("mobility_mph")
        if nc is not None and pnc is not None:
            facts.append(f"{name}: our no-control overall mobility is {nc:.1f} mph, the paper's {pnc:.2f} mph")
    L += [
        "The figures are **not expected to match** the paper's, and neither are the gains over the baselines. "
        "The paper's baselines break down into stop-and-go traffic; SUMO's congest much less"
        + (f" ({'; '.join(facts)})" if facts else "") + ". The reasons:",
        "",
        "- **Simulator and car following.** The paper uses PTV VISSIM (Wiedemann 74/99 psycho-physical car following, "
        "stochastic driver behaviour, VISSIM's own merging and lane-change rules). This project uses SUMO with "
        "Krauss car following at sigma = 0 (no random dawdling: automated vehicles) and LC2013 lane changing, whose "
        "cooperative and speed-gain changes open gaps for merging cars. Shockwaves from forced merges, which make the "
        "paper's no-control case collapse to ~28 mph, are much weaker in SUMO.",
        "- **Network geometry.** The paper models SR-91 E at the Serfas Club Dr on-ramp (Corona, CA) with its real "
        "geometry; the built-in scenarios use an idealised two-lane mainline with a single-lane ramp and a 300 m acceleration "
        "lane (sim_harness/scenario.py). Lane count, lengths and the detection extent all change VMT, VHT and where "
        "a queue forms.",
        "- **Unstated parameters.** The paper does not give VISSIM's driving-behaviour parameters, the desired-speed "
        "distribution, the vehicle mix, warm-up, seeds or the fuel model's constants (its reference gives only the "
        "form of eq. 8; we use the widely re-used constants, see paper_results.json). Our vehicle model is set so a "
        "lane carries ~1800 veh/h, the paper's observed merge capacity.",
        "- **Metrics domain.** VMT/VHT here are over the modelled network only; time spent waiting to enter the "
        "network (SUMO delays unsafe insertions) is not in VHT (summary.json `demand.latent_delay_h` reports it).",
        "",
        "So compare the *ordering* of strategies and the direction of the effects, not the numbers.",
        "",
    ]
    return L


def build_report(col: Collected, paper: dict | None = None) -> str:
    paper = paper if paper is not None else paper_reference()
    cells = sorted({(r.scenario, r.duration_s) for r in col.runs},
                   key=lambda c: (c[0] not in PAPER_SCENARIOS, c[0], -c[1]))
    sumo = sorted({str(r.summary["run"].get("sumo_version", "?")) for r in col.runs})
    L = ["# Results beside the paper (Zhao, Wu, Wang, Barth: eco-ramp merging, Tables II and III)", "",
         f"Paper's simulator: {paper.get('simulator', 'PTV VISSIM')}. Ours: SUMO {', '.join(sumo)} via libsumo, this project's "
         "strategies (sim_harness/strategies.py, closed_loop.py). Units: mph and US mpg (fuel from eq. 8).", ""]
    sections: dict[str, dict] = {}
    for name, dur in cells:
        lines, means = scenario_section(name, dur, [r for r in col.runs if (r.scenario, r.duration_s) == (name, dur)], paper)
        L += lines
        sections.setdefault(name, means)  # the longest runs of a scenario speak for it below
    missing = [n for n in PAPER_SCENARIOS if n not in sections]
    if missing:
        L += [f"No runs for {', '.join(missing)}: run it with `ecoramp run --scenario {missing[0]} --strategy ...`.", ""]
    L += differences_section(sections, paper)
    if col.notes:
        L += ["## Notes", ""] + [f"- {n}" for n in col.notes] + [""]
    L += ["Sources: " + ", ".join(str(r.path) for r in sorted(col.runs, key=lambda r: str(r.path))), ""]
    return "\n".join(L)


DEFAULT_OUT = "runs/report.md"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="the paper's Table II/III from run directories, beside the paper's numbers",
        description="Print and write the paper's Table II/III layout (Mobility mph, Fuel mpg; Overall/Mainline/Ramp; "
        "Optimal Control / Ramp Metering / No Control, plus ALINEA if present) from run directories, beside the "
        "paper's numbers and headline gains. Several seeds per cell: mean ± 95 % CI.",
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories, or folders holding them")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="FILE.md", help=f"markdown file to write (default {DEFAULT_OUT})")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".md" or out.is_dir():
        raise UserError("--out", "a path to a .md file", args.out)
    text = build_report(collect(args.run_dirs))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
    except OSError as exc:
        where = "" if args.out != DEFAULT_OUT else " (the default; pass --out to write elsewhere)"
        raise UserError("--out", f"a .md file that can be created and written{where}", f"{out}: {exc.strerror}") from None
    print(text)
    print(f"written to {out}")
    return 0

"""`ecoramp run`: one scenario, one strategy, one run directory.

    ecoramp run --scenario scenario1|scenario2|PATH.toml
                --strategy no_control|ramp_metering|alinea|optimal_control
                [--seed N] [--duration S] [--scale-phases] [--step S] [--out DIR]
                [--opt KEY=VALUE ...] [--no-record] [--no-progress] [--quiet]

Arguments are parsed as text and checked here, so every bad value gets the one-line
`ecoramp: error: <argument>: expected ..., got ...` (exit 2).
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import tomllib
from pathlib import Path
from typing import Any

from messages.errors import SEED_MAX, UserError, is_seed

from .scenario import BUILTIN, load_scenario
from .strategies import STRATEGIES, add_strategy_arguments
from .sumo import STEP_MIN_S, whole_steps


def _float(name: str, text: str, *, lo: float | None = None, hi: float | None = None, strict: bool = True) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        v = math.nan
    ok = math.isfinite(v) and (lo is None or (v > lo if strict else v >= lo)) and (hi is None or v <= hi)
    if not ok:
        rng = f"{'>' if strict else '>='} {lo:g}" if lo is not None else ""
        rng += f"{' and ' if rng else ''}<= {hi:g}" if hi is not None else ""
        raise UserError(name, f"a number {rng}".strip(), text)
    return v


def parse_opts(items: list[str]) -> dict[str, Any]:
    """--opt KEY=VALUE pairs; VALUE is read as a TOML value when it parses, else as text."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError("--opt", "KEY=VALUE", item)
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
    return out


def options_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """Strategy options: --opt pairs (lead: merge flags from add_strategy_arguments here)."""
    return parse_opts(args.opt)


def _options_epilog() -> str:
    """Every strategy's --opt keys, from its OPTIONS table."""
    from .strategies import load_strategy  # noqa: PLC0415

    lines = ["strategy options (--opt KEY=VALUE):"]
    for name in STRATEGIES:
        table = getattr(load_strategy(name), "OPTIONS", {}) or {}
        lines.append(f"  {name}:" + ("" if table else " none"))
        for key, (_kind, default, text) in table.items():
            lines.append(f"    {key} (default {default!r}): {text}")
    return "\n".join(lines)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run",
        help="run one scenario with one strategy in SUMO and score it",
        description="Run a Table I scenario in SUMO with one strategy; writes config.toml, summary.json, "
        "vehicles.csv, trajectories.parquet, timeseries.csv, tripinfo.xml, SUMO's logs and inputs, and the "
        "Rerun recording.rrd into the run directory (optimal_control adds rsu.rrd, decisions.jsonl, "
        "rsu_stats.json, agent_stats.jsonl and the processes' logs).",
        epilog=_options_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scenario", required=True, metavar="NAME|PATH", help=f"{' | '.join(BUILTIN)} | PATH.toml")
    p.add_argument("--strategy", required=True, metavar="NAME", help=" | ".join(STRATEGIES))
    p.add_argument("--seed", default="1", metavar="N", help="random seed (demand and SUMO), default 1")
    p.add_argument("--duration", default=None, metavar="S",
                   help="simulated seconds (default: the scenario's phases, 1200 s); the demand schedule is truncated")
    p.add_argument("--scale-phases", action="store_true",
                   help="with --duration: scale every phase to fit instead of truncating")
    p.add_argument("--step", default="0.1", metavar="S", help="SUMO step length in s, default 0.1")
    p.add_argument("--out", default=None, metavar="DIR", help="run directory (default runs/SCENARIO_STRATEGY_sSEED)")
    p.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE", help="strategy option (repeatable)")
    p.add_argument("--no-record", dest="record", action="store_false",
                   help="do not write the Rerun recording (recording.rrd, and rsu.rrd for optimal_control)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar even on a terminal")
    p.add_argument("--quiet", action="store_true", help="do not print the result table")
    add_strategy_arguments(p)
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from .runner import format_table, run_scenario  # noqa: PLC0415

    if args.strategy not in STRATEGIES:
        raise UserError("--strategy", f"one of {', '.join(STRATEGIES)}", args.strategy)
    scenario = load_scenario(args.scenario)
    try:
        seed = int(args.seed)
    except ValueError:
        seed = None
    if not is_seed(seed):
        raise UserError("--seed", f"an integer 0 .. {SEED_MAX}", args.seed)
    step = _float("--step", args.step, lo=STEP_MIN_S, hi=1.0, strict=False)  # (run_scenario checks step_ok)
    duration = scenario.total_s
    if args.duration is not None:
        duration = _float("--duration", args.duration, lo=0.0)
        if duration < step:
            raise UserError("--duration", f"at least one step ({step:g} s)", args.duration)
        if not whole_steps(duration, step):
            raise UserError("--duration", f"a whole number of steps ({step:g} s)", args.duration)
        scenario = scenario.with_duration(duration, scale=args.scale_phases)
    elif args.scale_phases:
        raise UserError("--scale-phases", "to be used with --duration")
    if args.out is not None and not args.out.strip():
        raise UserError("--out", "a directory path (omit --out for runs/SCENARIO_STRATEGY_sSEED)", args.out)
    out = Path(args.out) if args.out is not None else Path("runs") / f"{scenario.name}_{args.strategy}_s{seed}"
    if out.exists() and not out.is_dir():
        raise UserError("--out", "a directory (new or existing)", str(out))
    summary = run_scenario(
        scenario, args.strategy, seed, out,
        duration_s=duration, step_s=step, options=options_from_args(args),
        progress=False if args.no_progress else None, record=args.record,
        config_extra={"scale_phases": bool(args.scale_phases)},
    )
    if not args.quiet:
        print(format_table(summary))
        print(f"run directory: {out}")
    if summary["run"]["partial"]:
        print(f"ecoramp: run interrupted at t = {summary['run']['simulated_s']:.1f} s; partial results in {out} "
              "(summary.json run.partial = true)", file=sys.stderr)
        return 128 + signal.Signals[summary["run"]["stopped_by"] or "SIGINT"]  # the shell's convention
    return 0

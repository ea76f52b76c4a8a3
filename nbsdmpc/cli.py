"""The `nbsdmpc` command (DESIGN section 4.1). Exit codes: 0 ok, 1 finished but failed its check,
2 bad input (one line on stderr, no traceback)."""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
from pathlib import Path

from nbsdmpc.errors import InputError, did_you_mean

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
DEFAULT_PLANNER = "nbs"


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2, instead of usage + message
        raise InputError(f"{self.prog}: {message}")


def _checked(convert, ok, expected: str):
    """An argparse type: `convert(text)` if it succeeds and passes `ok`, else 'expected <expected>, got ...'."""
    def parse(text: str):
        try:
            value = convert(text)
        except ValueError:
            value = None
        if value is None or not ok(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value
    return parse


def _integer(low: int):
    """An argparse type: an integer >= low."""
    return _checked(int, lambda v: v >= low, f"an integer >= {low}")


_positive = _checked(float, lambda v: math.isfinite(v) and v > 0, "a positive number")
_seconds = _checked(float, lambda v: math.isfinite(v) and v >= 0, "a number of seconds >= 0")
_seed = _checked(int, lambda v: 0 <= v < 2**32, "an integer seed in [0, 2^32)")


def _numbers(count: int):
    """An argparse type: `count` comma-separated finite numbers."""
    return _checked(lambda text: tuple(float(v) for v in text.split(",")),
                    lambda vs: len(vs) == count and all(math.isfinite(v) for v in vs),
                    f"{count} comma-separated numbers")


def _limits(text: str) -> dict[str, float]:
    """An argparse type: KEY=VALUE,... with positive finite values (the keys are checked by the exporter)."""
    out = {}
    for item in text.split(","):
        key, _, value = item.partition("=")
        try:
            out[key.strip()] = _positive(value)
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(f"expected KEY=VALUE,... with positive numbers, got {text!r}") from None
    return out


def _mode(text: str) -> str:
    from nbsdmpc.planners.nbs import MODES
    if text not in MODES:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(MODES)}, got {text!r}")
    return text


def _rule(text: str) -> str:
    from nbsdmpc.planners.nbs import RULES
    if text not in RULES:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(RULES)}, got {text!r}")
    return text


def _list(item):
    """An argparse type: a comma-separated list of distinct `item`s."""
    def parse(text: str) -> tuple:
        values = tuple(item(part.strip()) for part in text.split(",") if part.strip())
        if not values or len(set(values)) != len(values):
            raise argparse.ArgumentTypeError(f"expected distinct comma-separated values, got {text!r}")
        return values
    return parse


def _central_cell(text: str) -> tuple[str, int, int]:
    """An argparse item: SCENARIO:N:SEEDS, one centralized-MPC cell of `table1` above --central-max-agents."""
    scenario, n, seeds = (text.split(":") + ["", ""])[:3]
    if not (scenario and n.isdigit() and seeds.isdigit() and int(n) >= 1 and int(seeds) >= 1):
        raise argparse.ArgumentTypeError(f"expected SCENARIO:N:SEEDS with integers >= 1, got {text!r}")
    return scenario, int(n), int(seeds)


_sizes = _checked(lambda text: tuple(int(part) for part in text.split(",") if part.strip()),
                  lambda sizes: bool(sizes) and min(sizes) >= 1, "comma-separated integers >= 1")


def _executor_arguments(parser: argparse.ArgumentParser) -> None:
    """--executor and --address of run and compare: where the local solves run (nbsdmpc.ocp.parallel)."""
    parser.add_argument("--executor", choices=("local", "ray"),
                        help="local (default: processes of this machine) or ray (--workers Ray actors, 0 = one per CPU)")
    parser.add_argument("--address", help="with --executor ray: the Ray cluster's HOST:PORT (default: start a local Ray)")


def _executor_options(args) -> dict:
    """The planner options --workers, --executor, --address that were given."""
    if args.address and args.executor != "ray":
        raise InputError("--address: only with --executor ray")
    given = {"workers": args.workers, "executor": args.executor, "address": args.address}
    return {k: v for k, v in given.items() if v is not None}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="nbsdmpc", description="Formation changes of drone swarms with NBS-DMPC.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="run one planner on one scenario and write a checked run directory")
    run.add_argument("scenario", help="a scenario file or the name of a built-in scenario")
    run.add_argument("--planner", default=DEFAULT_PLANNER, help=f"planner name (default {DEFAULT_PLANNER})")
    run.add_argument("--out", type=Path, help="run directory (default runs/<scenario>-<planner>)")
    run.add_argument("--seed", type=_seed, help="override the scenario's seed")
    run.add_argument("--agents", type=_integer(1), help="override the number of drones")
    run.add_argument("--steps", type=_integer(1), help="simulate only this many control steps")
    run.add_argument("--workers", type=_integer(0),
                     help="worker processes for local solves (0 = one per core, 1 = serial; Ray actors with --executor ray)")
    _executor_arguments(run)
    run.add_argument("--checkpoint", type=Path,
                     help="keep the run's checkpoint in this file and resume from it (deleted once the run is complete)")
    run.add_argument("--checkpoint-every", type=_seconds, default=300.0,
                     help="seconds of wall time between checkpoints (default 300)")

    compare = sub.add_parser("compare", help="run several planners on one scenario and write a report")
    compare.add_argument("scenario", help="a scenario file or the name of a built-in scenario")
    compare.add_argument("--planners", default="nbs,central,decentral",
                         help="comma-separated planner names (default nbs,central,decentral)")
    compare.add_argument("--out", type=Path, help="report directory (default reports/<scenario>)")
    compare.add_argument("--seed", type=_seed, help="override the scenario's seed")
    compare.add_argument("--agents", type=_integer(1), help="override the number of drones")
    compare.add_argument("--workers", type=_integer(0), help="worker processes per planner")
    _executor_arguments(compare)
    compare.add_argument("--animate", action="store_true", help="also write show_<planner>.gif per planner")
    compare.add_argument("--checkpoint-every", type=_seconds, default=300.0,
                         help="seconds between checkpoints of each run in OUT/checkpoints/, resumed when the same "
                              "comparison is started again (default 300; 0 = none)")

    anim = sub.add_parser("animate", help="animate a run directory (top or front view and 3-D view) as a GIF or MP4")
    anim.add_argument("run_dir", type=Path)
    anim.add_argument("--out", type=Path, help="show.gif or show.mp4 (default DIR/show.gif; MP4 needs ffmpeg)")
    anim.add_argument("--max-frames", type=_integer(2), default=None, help="subsample to at most this many frames")
    anim.add_argument("--fps", type=_integer(1), default=None, help="frames per second")

    export = sub.add_parser("export", help="export a checked run for show tools (csv, skybrush-csv, crazyswarm)")
    export.add_argument("run_dir", type=Path)
    export.add_argument("--format", required=True, help="csv | skybrush-csv | crazyswarm")
    export.add_argument("--out", type=Path, help="output directory (zip file for skybrush-csv); default DIR/export/")
    export.add_argument("--area", type=_numbers(6), help="xmin,ymin,zmin,xmax,ymax,zmax: scale the show into it")
    export.add_argument("--d-safe", type=_positive, help="separation the flying drones need (default the run's)")
    export.add_argument("--tolerance", type=_positive, help="crazyswarm: max fitting error in m (default 0.05, times the scale when --area shrinks the show)")
    export.add_argument("--force", action="store_true", help="export even if closer than d_safe")
    export.add_argument("--limits", type=_limits,
                        help="skybrush-csv: KEY=VALUE,... overriding Skybrush Studio's default safety limits")
    export.add_argument("--split", action="store_true",
                        help="crazyswarm: a show of more pieces than the firmware holds as uploads part_00/, ...")

    conv = sub.add_parser("convergence", help="convergence study of the NBS-DMPC bargaining (issue 7)")
    conv.add_argument("scenario", help="a scenario file or the name of a built-in scenario")
    conv.add_argument("--agents", type=_list(_integer(2)), help="comma-separated N (default: the scenario's)")
    conv.add_argument("--sigma", type=_list(_positive), default="0.003,0.01,0.03", help="σ values to vary")
    conv.add_argument("--tolerance", type=_list(_positive), default="1e-2,1e-3,1e-4", help="ε values to vary")
    conv.add_argument("--max-iterations", type=_list(_integer(1)), default="5,10,20", help="P_max values to vary")
    conv.add_argument("--mode", type=_list(_mode), default="jacobi,gauss-seidel", help="modes to compare")
    conv.add_argument("--steps", type=_integer(1), default=300,
                      help="closed-loop steps per run (default 300, capped at the scenario's duration)")
    conv.add_argument("--sensitivity-agents", type=_integer(2), help="N of the sensitivity runs (default: the smallest N whose base run had a conflict step)")
    conv.add_argument("--samples", type=_integer(1), default=5, help="sampled steps for the figures")
    conv.add_argument("--rules", type=_list(_rule), default="nash,seed", help="bargaining rules of the scaling runs")
    conv.add_argument("--scaling-modes", type=_list(_mode), default=(),
                      help="modes of the scaling runs, e.g. jacobi,schwarz (default: the scenario's; schwarz: nash rule only)")
    conv.add_argument("--modes-max-agents", type=_integer(2),
                      help="largest N of the scaling runs in the modes after the first of --scaling-modes (default: every N)")
    conv.add_argument("--scaled", action="store_true",
                      help="grow the show with N at constant slot spacing (N-scaling at constant density)")
    conv.add_argument("--optimality-max-agents", type=_integer(2), default=10,
                      help="largest N compared with the centralized NBS (default 10)")
    conv.add_argument("--optimality-samples", type=_integer(1), default=20,
                      help="sampled conflict steps compared with the centralized NBS (default 20)")
    conv.add_argument("--out", type=Path, help="report directory (default reports/convergence_<scenario>)")
    conv.add_argument("--seed", type=_seed, help="override the scenario's seed")
    conv.add_argument("--workers", type=_integer(0), default=0, help="runs at once (0 = one per core)")
    conv.add_argument("--checkpoint-every", type=_seconds, default=300.0,
                      help="seconds between checkpoints of each flight in OUT/checkpoints/, where finished runs wait "
                           "too: the same study started again resumes them (default 300; 0: none)")

    check = sub.add_parser("check", help="independent continuous-time safety check of a run directory")
    check.add_argument("run_dir", type=Path)

    bench = sub.add_parser("bench", help="measure the planners' compute times in one run and write bench.md")
    bench.add_argument("--out", type=Path, default=Path("reports/bench"), help="report directory (default reports/bench)")
    bench.add_argument("--agents", default="25,50,100,200,400,1000", help="fleet sizes for NBS-DMPC and decentralized MPC")
    bench.add_argument("--central-agents", default="10", help="fleet sizes for centralized MPC (default 10)")
    bench.add_argument("--qp-agents", default="50,100,200", help="fleet sizes for the QP DMPC planners")
    bench.add_argument("--swap-agents", default="100", help="fleet sizes of the full antipodal swaps (default 100)")
    bench.add_argument("--ray-agents", default="", help="shows flown again on Ray actors, to compare with the local "
                       "runs (default: the largest of --agents; 'none': skip)")
    bench.add_argument("--ray-workers", type=_integer(1), default=2, help="Ray actors (CPUs of the local Ray; default 2)")
    bench.add_argument("--steps", type=_integer(1), default=200, help="closed-loop steps per run (default 200)")
    bench.add_argument("--workers", type=_integer(0), help="worker processes per planner")
    sweep = sub.add_parser("sweep", help="success rate, computation time and length over fleet sizes and trials")
    sweep.add_argument("scenario", help="a scenario file or the name of a built-in scenario")
    sweep.add_argument("--planner", default=DEFAULT_PLANNER,
                       help=f"planner name, or comma-separated names flown on the same trials (default {DEFAULT_PLANNER})")
    sweep.add_argument("--agents", type=_sizes, help="comma-separated fleet sizes (default the scenario's)")
    sweep.add_argument("--trials", type=_integer(1), default=10, help="trials per fleet size (default 10)")
    sweep.add_argument("--executor", default="process", help="process (default), serial or ray")
    sweep.add_argument("--address", help="Ray cluster address (default: a local Ray)")
    sweep.add_argument("--out", type=Path, help="sweep directory (default runs/sweep-<scenario>-<planner>)")
    sweep.add_argument("--seed", type=_seed, help="base seed (default the scenario's); trial t uses base + t")
    sweep.add_argument("--workers", type=_integer(0), default=0, help="parallel trials (0 = one per core)")
    sweep.add_argument("--keep-runs", action="store_true", help="keep every trial's run directory under runs/")
    sweep.add_argument("--density", type=_positive, help="drones per m^3: the workspace becomes a cube of N / density")
    sweep.add_argument("--assignment", help="target assignment for every trial: hungarian, swap or fixed")

    table1 = sub.add_parser("table1", help="NBS-DMPC against centralized and decentralized MPC, Table 1 of the "
                            "NBS-DMPC write-up, over scenarios x N x seeds x planner variants")
    table1.add_argument("--scenarios", type=_list(str), help="comma-separated scenarios (default the Table 1 family)")
    table1.add_argument("--agents", type=_sizes, default=(50, 100, 200), help="fleet sizes (default 50,100,200)")
    table1.add_argument("--seeds", type=_integer(1), default=10, help="seeds 0..S-1 per cell (default 10)")
    table1.add_argument("--variants", type=_list(str), help="planner variants (default: nbs, decentral, central, the "
                                                             "ablations but central-hard-only)")
    table1.add_argument("--central-max-agents", type=_integer(1), default=50,
                        help="centralized MPC with every seed up to this N (default 50)")
    table1.add_argument("--central-beyond", type=_list(_central_cell), default=(("line_swap", 100, 3),),
                        help="comma-separated SCENARIO:N:SEEDS: centralized MPC above --central-max-agents only "
                             "there, with that many seeds (default line_swap:100:3)")
    table1.add_argument("--jitter", type=float, default=0.1, help="start jitter, fraction of d_safe (default 0.1)")
    table1.add_argument("--steps", type=_integer(1), help="simulate only this many control steps per run")
    table1.add_argument("--workers", type=_integer(0), default=0, help="parallel runs (0 = one per core)")
    table1.add_argument("--out", type=Path, default=Path("reports/table1"), help="study directory")
    table1.add_argument("--merge", type=_list(Path), default=(),
                        help="comma-separated runs.csv of other studies: add the runs this one lacks")
    table1.add_argument("--checkpoint-every", type=_seconds, default=300.0,
                        help="seconds between checkpoints of each run in OUT/checkpoints/, resumed by a restart "
                             "(default 300; 0 = none)")
    table1.add_argument("--report-only", action="store_true",
                        help="fly nothing: rewrite table.csv, report.md and the figures from runs.csv")

    sub.add_parser("scenarios", help="list the built-in scenarios")
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        commands = {"run": cmd_run, "compare": cmd_compare, "check": cmd_check, "scenarios": cmd_scenarios,
                    "bench": cmd_bench, "animate": cmd_animate, "export": cmd_export,
                    "convergence": cmd_convergence, "sweep": cmd_sweep, "table1": cmd_table1}
        return commands[args.command](args)
    except InputError as exc:
        print(f"nbsdmpc: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def cmd_run(args) -> int:
    from nbsdmpc.io import rundir
    from nbsdmpc.planners.base import make_planner
    from nbsdmpc.problem import scenario
    from nbsdmpc.sim.checkpoint import Checkpointing
    from nbsdmpc.sim.closed_loop import simulate

    sc = scenario.load(args.scenario, n_agents=args.agents, seed=args.seed)
    planner = make_planner(args.planner, **_executor_options(args))
    out = args.out or Path("runs") / f"{sc.name}-{args.planner}"
    _require_dir(out)
    if args.checkpoint and args.checkpoint.is_dir():
        raise InputError(f"--checkpoint: {args.checkpoint} is a directory; expected a file name")
    checkpoint = Checkpointing(args.checkpoint, args.checkpoint_every) if args.checkpoint else None
    with _stoppable(signal.SIGTERM, signal.SIGINT):
        result = simulate(sc, planner, n_steps=args.steps, checkpoint=checkpoint)
    values, report = rundir.write(result, out)
    _print_metrics(values, out)
    if not result.complete:
        kept = f"; {args.checkpoint} resumes it" if checkpoint and args.checkpoint.exists() else ""
        print(f"interrupted after {values['steps']} steps; {out} holds them{kept}", file=sys.stderr)
    for violation in report.violations[:5]:
        print(f"  {violation.describe()}")
    return EXIT_OK if values["success"] else EXIT_FAILED


def cmd_compare(args) -> int:
    from nbsdmpc.planners.base import planner_names
    from nbsdmpc.problem import scenario
    from nbsdmpc.studies import compare as report

    sc = scenario.load(args.scenario, n_agents=args.agents, seed=args.seed)
    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    known = planner_names()
    for name in planners:
        if name not in known:
            raise InputError(f"--planners: unknown planner \"{name}\"{did_you_mean(name, known)}; "
                             f"expected names from {', '.join(known)}")
    if not planners or len(set(planners)) != len(planners):
        raise InputError(f"--planners: expected distinct planner names, got {args.planners!r}")
    out = args.out or Path("reports") / sc.name
    _require_dir(out)
    with _stoppable(signal.SIGTERM, signal.SIGINT):
        rows = report.compare(sc, planners, out, animate=args.animate, options=_executor_options(args),
                              checkpoint_every_s=args.checkpoint_every)
    print(f"wrote {out}/report.md")
    for name, row in rows.items():
        if "error" in row:
            print(f"  {name:10s} not applicable: {row['error']}")
        else:
            print(f"  {name:10s} energy {row['energy_kj']:.1f} kJ, tracking {row['tracking_error_m']:.3f} m, "
                  f"collisions {row['collision_rate_pct']:.1f} %, {row['compute_time_per_step_s']:.3f} s/step, "
                  f"success {row['success']}")
    return EXIT_OK if all(r.get("success") for r in rows.values()) else EXIT_FAILED


def cmd_convergence(args) -> int:
    from nbsdmpc.problem import scenario
    from nbsdmpc.studies import convergence

    sc = scenario.load(args.scenario, seed=args.seed)
    agents = args.agents or (sc.n_agents,)
    out = args.out or Path("reports") / f"convergence_{sc.name}"
    _require_dir(out)
    study = convergence.Study(
        scenario=args.scenario, agents=agents, sigmas=args.sigma, tolerances=args.tolerance,
        max_iterations=args.max_iterations, modes=args.mode, steps=min(args.steps, sc.n_steps),
        sensitivity_agents=args.sensitivity_agents, samples=args.samples, seed=args.seed, rules=args.rules,
        scaling_modes=args.scaling_modes, modes_max_agents=args.modes_max_agents,
        optimality_max_agents=args.optimality_max_agents, optimality_samples=args.optimality_samples,
        scaled=args.scaled, workers=args.workers, checkpoint_every_s=args.checkpoint_every,
        command="nbsdmpc " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["convergence"] else "")
    with _stoppable(signal.SIGTERM):
        result = convergence.run(study, out)
    print(f"wrote {out}/convergence.md ({result['wall_s'] / 60:.1f} min)")
    for s in result["runs"]:
        print(f"  {s['label']:44s} iterations {s['iterations_mean']:.2f} (max {s['iterations_max']}), "
              f"G monotone {100 * s['monotone_share']:.1f} %, conflict steps {s['conflict_steps']}")
    return EXIT_OK


def cmd_sweep(args) -> int:
    from nbsdmpc.problem import scenario
    from nbsdmpc.studies.sweep import SweepConfig, sweep

    agents = args.agents or (scenario.load(args.scenario, seed=args.seed).n_agents,)
    name = Path(args.scenario).stem
    planners = tuple(p.strip() for p in args.planner.split(","))
    out = args.out or Path("runs") / f"sweep-{name}-{'+'.join(planners)}"
    config = SweepConfig(args.scenario, planners, agents, args.trials, args.executor, args.address, out,
                         args.seed, density=args.density, assignment=args.assignment, workers=args.workers,
                         keep_runs=args.keep_runs)
    if not _resumable(lambda: sweep(config), f"{out}/sweep.csv holds the finished trials"):
        return EXIT_FAILED
    print(f"wrote {out}/sweep.md, sweep.csv, sweep.png")
    print((out / "sweep.md").read_text())
    return EXIT_OK


def cmd_table1(args) -> int:
    from nbsdmpc.studies.table1 import FAMILY, GRID, Table1Config, run

    config = Table1Config(args.scenarios or FAMILY, args.agents, args.seeds, args.variants or GRID,
                          args.central_max_agents, args.central_beyond, args.jitter, args.steps, args.workers, args.out,
                          merge=args.merge, fly=not args.report_only, checkpoint_every_s=args.checkpoint_every)
    if not _resumable(lambda: run(config), f"{args.out}/runs.csv holds the finished runs"):
        return EXIT_FAILED
    print(f"wrote {args.out}/report.md, table.csv, runs.csv, table1.png")
    return EXIT_OK


def _resumable(study, holds: str) -> bool:
    """Run a resumable study; on Ctrl-C or SIGTERM say what was kept and return False."""
    try:
        with _stoppable(signal.SIGTERM):
            study()
    except KeyboardInterrupt:
        print(f"interrupted; {holds} (run again to resume)", file=sys.stderr)
        return False
    return True


def cmd_check(args) -> int:
    from nbsdmpc.check.safety import check_run

    if not (args.run_dir / "trajectory.csv").is_file() or not (args.run_dir / "run.json").is_file():
        raise InputError(f"{args.run_dir}: not a run directory; expected run.json and trajectory.csv in it")
    report = check_run(args.run_dir)
    print(f"min separation {report.min_separation_m:.4g} m (ellipsoidal), "
          f"collision rate {report.collision_rate_pct:.3g} %, {len(report.violations)} violation(s)")
    if report.ok:
        print("ok: no collision, obstacle, workspace or limit violation in continuous time")
        return EXIT_OK
    worst = report.worst()
    print(f"worst: {worst.describe()}")
    for violation in report.violations[:20]:
        print(f"  {violation.describe()}")
    return EXIT_FAILED


def cmd_bench(args) -> int:
    from nbsdmpc.studies.bench import BenchSettings, bench, parse_agents

    agents = parse_agents(args.agents, "--agents")
    ray_agents = () if args.ray_agents == "none" else (parse_agents(args.ray_agents, "--ray-agents") if args.ray_agents
                                                        else (max(agents),))
    settings = BenchSettings(
        agents=agents, central_agents=parse_agents(args.central_agents, "--central-agents"),
        qp_agents=parse_agents(args.qp_agents, "--qp-agents"), swap_agents=parse_agents(args.swap_agents, "--swap-agents"),
        steps=args.steps, workers=args.workers, ray_agents=ray_agents, ray_workers=args.ray_workers)
    _require_dir(args.out)
    try:
        with _stoppable(signal.SIGTERM):
            result = bench(args.out, settings)
    except KeyboardInterrupt:
        print(f"interrupted; {args.out}/bench.md holds the runs that finished", file=sys.stderr)
        return EXIT_FAILED
    print(f"wrote {args.out}/bench.md; NBS-DMPC scaling exponent {result['nbs_scaling_exponent']}")
    return EXIT_OK


def cmd_animate(args) -> int:
    from nbsdmpc.viz.animate import animate

    options = {k: v for k, v in (("max_frames", args.max_frames), ("fps", args.fps)) if v is not None}
    result = animate(args.run_dir, args.out, **options)
    print(f"wrote {result.path} ({result.frames} frames, {result.view} view, in {result.seconds:.1f} s; near misses in "
          f"{result.near_miss_frames} frames, closer than d_safe in {result.collision_frames})")
    return EXIT_OK


def cmd_export(args) -> int:
    from nbsdmpc.io.export import export

    r = export(args.run_dir, args.format, args.out, area=args.area, d_safe=args.d_safe, force=args.force,
               tolerance=args.tolerance, split=args.split, limits=args.limits)
    pieces = "" if r.pieces is None else f", {r.pieces} polynomial pieces per drone"
    if r.parts:
        pieces += f" in {len(r.parts)} uploads starting at {', '.join(f'{s:g}' for s in r.parts)} s"
    print(f"wrote {r.path} ({r.files} drones, {args.format}{pieces}); max position error {r.max_error_m:.3g} m; "
          f"scale {r.placement.scale:.4g}, offset {[round(o, 3) for o in r.placement.offset]}; "
          f"checked min distance {r.min_separation_m:.4g} m (d_safe {r.d_safe:g} m); max speed {r.max_speed_m_s:.3g} m/s; "
          f"manifest {r.manifest}")
    for warning in r.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    return EXIT_OK


def cmd_scenarios(args) -> int:
    from nbsdmpc.problem.scenario import builtin_names, load

    for name in builtin_names():
        sc = load(name)
        print(f"{name:24s} {sc.model_name:18s} N={sc.n_agents:<5d} {sc.description}")
    return EXIT_OK


def _print_metrics(values: dict, out: Path) -> None:
    print(f"wrote {out}/ (run.json, trajectory.csv, metrics.json, safety.json)")
    for key, value in values.items():
        print(f"  {key:32s} {value}")


def _require_dir(out: Path) -> None:
    """--out may be a new path or an existing directory, not an existing file."""
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} exists and is not a directory")


@contextlib.contextmanager
def _stoppable(*signals: int):
    """The given signals stop the work like Ctrl-C while it runs; the previous handlers come back after."""
    previous = {s: signal.signal(s, _interrupt) for s in signals}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _interrupt(signum, frame):
    """Stop the run: the flag ends the loop even when a solver swallows the KeyboardInterrupt (CasADi does)."""
    from nbsdmpc.sim.closed_loop import request_stop
    request_stop()
    raise KeyboardInterrupt


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

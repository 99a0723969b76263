"""``launch.py experiment``, ``report``, ``ablation`` and ``conformance``: the commands beside a
run's own processes. ``experiment`` runs the paper's experiment (``experiment/experiment.py``) and
writes its report; ``report`` writes the report again from what an experiment directory holds
(``experiment/report/write.py``); ``ablation`` reads one kept result's arms against another's,
seed by seed (``experiment/report/ablation_text.py``); ``conformance`` checks another
implementation's learner or game against the protocol (``protocol/conformance/``). Each imports its work only when it runs."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from experiment.options import check_backend, fail, portable_kernels_option, progress_option
from experiment.design.spec import PROFILE_NAMES, profile_help
from protocol.fields import DEFAULT_ENDPOINT


@click.command(short_help="The paper's experiment: experts, runs, report.")
@click.option("--profile", type=click.Choice(PROFILE_NAMES),
              default="quick", show_default=True,
              help=profile_help())
@click.option("--spec", "spec_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Run the experiment of this spec file (TOML: copy one of experiment/specs/ and "
                   "edit it) instead of --profile's.")
@click.option("--out", "exp_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Experiment directory (default: runs/experiment-PROFILE).")
@click.option("--seeds", type=click.IntRange(min=1), help="Seeds per configuration "
                                                          "(default: the profile's).")
@click.option("--parallel", type=click.IntRange(min=1), default=None,
              help="Runs at once (each is a game and a learner process)  [default: as many "
                   "as keep every core busy, printed at start (experiment/runs/cores.py); with "
                   "--ray, as many as the cluster holds]")
@click.option("--ray", "ray_address", is_flag=False, flag_value="local", default=None,
              metavar="[ADDRESS]", help="Run every incomplete run as a Ray task: on the cluster "
              "at ADDRESS (e.g. ray://head:10001 or auto), or alone, a local instance. The "
              "experiment directory and the repository must be at the same paths on every node.")
@click.option("--cpus-per-run", type=click.FloatRange(min=0.1), default=1.0, show_default=True,
              help="With --ray: the CPUs Ray reserves for each run.")
@click.option("--gpus-per-run", type=click.FloatRange(min=0), default=None,
              help="With --ray: the GPUs Ray reserves for each run (then it trains on cuda) "
                   "[default: 1 for the paper profile, else 0]")
@click.option("--expert", type=click.Path(dir_okay=False, path_type=Path),
              help="Reuse this source-task network instead of training one.")
@click.option("--student-init", type=click.Choice(["expert", "random"]), default=None,
              help="ε_T-greedy students start from the expert's weights (the paper) or from "
                   "random ones (separates the two effects)  [default: the spec's "
                   "student_start, expert in the shipped ones]")
@click.option("--print-commands", is_flag=True,
              help="Write every run's config and print one command per run not yet complete, "
                   "for a scheduler; train nothing.")
@click.option("--backend", default=None, callback=check_backend,
              help="Learner backend of every run (default: the profile's: numpy-dqn for quick "
                   "and smoke, torch-dqn for pixels and paper).")
@click.option("--set", "settings", multiple=True, metavar="SECTION.FIELD=VALUE",
              help="Set a field of every run's config (the experts' and, under the experiment's "
                   "own schedules of ε, T_tran, budget and evaluation, the target runs'), e.g. "
                   "--set learner.dqn.lr=0.0005; repeatable.")
@progress_option
@portable_kernels_option
def experiment(profile, spec_path, exp_dir, seeds, parallel, ray_address, cpus_per_run,
               gpus_per_run, expert, student_init, print_commands, backend, settings,
               progress) -> None:  # type: ignore[no-untyped-def]
    """The paper's experiment: the source-task experts, then the profile's configurations
    (bootstrap, copy expert, ε_T-greedy's transfer periods, matched copy expert, each with its
    frozen twin where the profile has them) on its main task and sensitivity tasks, then the
    report. Rerun to resume."""
    from dataclasses import replace

    from experiment.design.config import apply_settings
    from experiment.design.plan import PROFILES
    from experiment.runs.execute import ExperimentRefused
    from experiment.experiment import run_experiment
    from protocol.checkpoint import CheckpointError

    if spec_path is not None:
        from experiment.design.plan import profile_from_spec
        from experiment.design.spec import SpecError

        try:
            chosen = profile_from_spec(spec_path)
        except SpecError as exc:
            fail(str(exc))
        profile = spec_path.stem  # runs/experiment-STEM: never a shipped profile's directory
    else:
        chosen = PROFILES[profile]
    exp_dir = exp_dir or Path("runs") / f"experiment-{profile}"
    if settings:
        from experiment.runs.limits import check_memory

        try:
            chosen = replace(chosen, base=apply_settings(chosen.base, settings))
            check_memory(chosen.base)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--set") from None
    on_ray = None
    if ray_address and not print_commands:
        from experiment.runs.cluster import (
            ClusterError, check_fits, check_resources, cluster_slots, connect,
        )
        from experiment.runs.execute import OnRay

        gpus = gpus_per_run if gpus_per_run is not None else \
            1.0 if chosen.base_name == "paper" else 0.0
        try:
            check_resources(cpus_per_run, gpus)
            ray = connect(ray_address)
            check_fits(ray, cpus_per_run, gpus)
        except (ClusterError, ValueError) as exc:
            fail(str(exc))
        on_ray = OnRay(ray, cpus_per_run, gpus)
        parallel = parallel or cluster_slots(ray, cpus_per_run, gpus)
        click.echo(f"experiment: on Ray ({ray_address}), {parallel} run(s) at once, each "
                   f"{cpus_per_run:g} CPU(s)" + (f" and {gpus:g} GPU(s)" if gpus else ""))
    if parallel is None and not print_commands:
        from experiment.runs.cores import choose

        parallel, why = choose(chosen.base)
        click.echo(f"experiment: {why}")
    started = time.monotonic()
    try:
        failed = run_experiment(exp_dir, chosen, seeds, backend, parallel or 2, expert,
                                student_init, print_commands, progress,
                                command=" ".join(["python", "launch.py", *sys.argv[1:]]),
                                on_ray=on_ray)
    except KeyboardInterrupt:
        fail(f"interrupted; rerun the same command to resume ({exp_dir})")
    except (FileNotFoundError, ExperimentRefused, CheckpointError, ValueError) as exc:
        fail(str(exc))
    if print_commands:
        return
    if failed:
        fail(f"{len(failed)} run(s) failed: {', '.join(failed)}; rerun the same command to "
             f"retry them ({exp_dir})")
    click.echo(f"experiment complete in {(time.monotonic() - started) / 60:.1f} min: {exp_dir}")
    _write_report(exp_dir)


def _write_report(exp_dir: Path, resamples: int = 2000, out: Path | None = None,
                  force: bool = False) -> None:
    from experiment.analysis.load import ExperimentUnreadable
    from experiment.report.write import ReportRefused, write_report

    click.echo("report: analysing the runs and simulating the decision rules' error rates "
               "(about a minute) ...")
    try:
        path = write_report(exp_dir, resamples=resamples, out_dir=out, force=force)
    except (FileNotFoundError, ReportRefused, ExperimentUnreadable) as exc:
        fail(str(exc))
    click.echo(f"report: {path}")


@click.command(short_help="REPORT.md, Figs. 6-8 and the claims of an experiment.")
@click.argument("exp_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--resamples", type=click.IntRange(min=100), default=2000, show_default=True,
              help="Bootstrap resamples (and permutations of the variance test) per interval.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path),
              help="Write REPORT.md, metrics.json and the figures here (default: EXP_DIR).")
@click.option("--force", is_flag=True,
              help="Replace a report even if it was made from more complete runs than EXP_DIR "
                   "has now.")
def report(exp_dir, resamples, out, force) -> None:  # type: ignore[no-untyped-def]
    """Figs. 6 to 8 per task, the claims table with paired tests, Holm-adjusted verdicts and
    sizes, and the decision rules' simulated error rates, from whatever run directories EXP_DIR
    holds (REPORT.md, metrics.json). A report is never replaced by one of fewer runs (a kept
    result directory holds no runs) unless --force."""
    _write_report(exp_dir, resamples, out, force)


def _pair(ctx, param, values):  # type: ignore[no-untyped-def]
    pairs = []
    for value in values:
        base, sep, variant = value.partition("=")
        if not (sep and base and variant):
            raise click.BadParameter(f"{value!r} is not BASE_ARM=VARIANT_ARM", ctx, param)
        pairs.append((base, variant))
    return pairs


@click.command(short_help="An ablation: a result's arms against another result's, by seed.")
@click.argument("base_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("variant_dir", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--pair", "pairs", multiple=True, required=True, callback=_pair,
              metavar="BASE_ARM=VARIANT_ARM",
              help="A configuration of BASE_DIR and the one of VARIANT_DIR that changes it, "
                   "e.g. bootstrap=bootstrap_replay_1pct; repeatable (one family, Holm).")
@click.option("--task", default=None, help="The task (default: BASE_DIR's main task).")
@click.option("--resamples", type=click.IntRange(min=100), default=2000, show_default=True,
              help="Bootstrap resamples per interval.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="The markdown file to write (default: VARIANT_DIR/ABLATION.md).")
def ablation(base_dir, variant_dir, pairs, task, resamples, out) -> None:  # type: ignore[no-untyped-def]
    """Each --pair's variant arm (VARIANT_DIR) against its base arm (BASE_DIR), seed by seed:
    greedy success final and after the transfer window, sign-flip tests with Holm, and each
    side's collapses and plateau. Both are result directories (experiment.json, metrics.json,
    as `report` writes them, so kept results under results/ will do); refused unless every
    paired seed has the same expert, budget and transfer window on both sides."""
    from experiment.analysis.ablation import AblationRefused
    from experiment.report.ablation_text import write_ablation

    command = "python launch.py ablation " + " ".join(
        [str(base_dir), str(variant_dir), *[f"--pair {b}={v}" for b, v in pairs],
         *([f"--task {task}"] if task else []),
         *([f"--resamples {resamples}"] if resamples != 2000 else []),
         *([f"--out {out}"] if out else [])])
    try:
        path = write_ablation(base_dir, variant_dir, pairs,
                              out or Path(variant_dir) / "ABLATION.md", task=task,
                              resamples=resamples, command=command)
    except AblationRefused as exc:
        fail(f"ablation: {exc}")
    click.echo(f"ablation: {path}")


@click.group(short_help="Check a learner or game endpoint against the protocol.")
def conformance() -> None:
    """Check a learner or a game endpoint (yours, in any language) against the protocol."""


def _kit_command(side: str, endpoint_help: str, config_help: str, doc: str,
                 run: Callable[[str, Any], list]) -> click.Command:  # type: ignore[type-arg]
    """``conformance SIDE``: the endpoint and the config.json of the process checked, then
    ``run(endpoint, config)``'s checks printed, exit 1 if one failed; a refusal (a ValueError,
    e.g. a non-loopback endpoint, protocol/security.py) is one line. Both kits' commands are
    made here, so the two cannot drift apart."""

    @conformance.command(side, help=doc)
    @click.option("--endpoint", default=DEFAULT_ENDPOINT, show_default=True, help=endpoint_help)
    @click.option("--config", "config_path", required=True,
                  type=click.Path(exists=True, dir_okay=False, path_type=Path), help=config_help)
    def command(endpoint: str, config_path: Path) -> None:
        from experiment.design.config import load_config

        try:
            checks = run(endpoint, load_config(config_path))
        except ValueError as exc:
            fail(f"conformance: {exc}")
        _print_checks(checks)

    return command


def _check_learner(endpoint: str, config: Any) -> list:  # type: ignore[type-arg]
    from experiment.design.config import config_hash
    from game.config import env_spec
    from protocol.conformance import check_learner

    return check_learner(endpoint, env_spec(config.env), config_hash(config),
                         mode=config.acting.mode, games=config.learner.games)


def _check_game(endpoint: str, config: Any) -> list:  # type: ignore[type-arg]
    from game.config import env_spec
    from protocol.conformance import check_game

    return check_game(endpoint, env_spec(config.env), config.acting.weight_period,
                      config.acting.weight_lag, config.total_frames, mode=config.acting.mode)


conformance_learner = _kit_command(
    "learner", "The learner's endpoint.", "The config.json the learner was started with.",
    "Drive the learner at ENDPOINT as a scripted game and print each check.", _check_learner)
conformance_game = _kit_command(
    "game", "The endpoint to bind; start the game with --connect to it.",
    "The config.json the game is started with.",
    "Act as a scripted learner on ENDPOINT and check the game that connects.", _check_game)


def _print_checks(checks) -> None:  # type: ignore[no-untyped-def]
    from protocol.conformance import format_checks

    click.echo(format_checks(checks))
    if not all(c.passed for c in checks):
        sys.exit(1)

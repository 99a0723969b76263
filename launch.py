#!/usr/bin/env python
"""The command line of the project: ``python launch.py --help`` lists every command."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

# One BLAS thread per process: a game and a learner share two cores, and numpy's default of one
# thread per core collapses when they are busy (numpy reads this when it is first imported).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import click  # noqa: E402

from game.world import TASKS  # noqa: E402  (numpy only: every command needs it anyway)

TASK_NAMES = sorted(TASKS)


class _Commands(click.Group):
    """The command group; a resource fault anywhere (a full disk, a read-only directory, too
    many open files) ends the command in one line saying what to free, not a traceback."""

    def invoke(self, ctx: click.Context):  # type: ignore[no-untyped-def]
        try:
            return super().invoke(ctx)
        except OSError as exc:
            from protocol.checkpoint import disk_fault

            where = Path(exc.filename) if getattr(exc, "filename", None) else Path(".")
            fail(f"{ctx.invoked_subcommand or 'launch.py'}: {disk_fault(where, exc)}")


@click.group(cls=_Commands, context_settings={"help_option_names": ["-h", "--help"]})
def cli() -> None:
    """Transfer reinforcement learning for collision avoidance (Liu and Jin), split into a game
    process and a learner process."""



# ------------------------------------------------------------------------------- run config
def config_options(f):  # type: ignore[no-untyped-def]
    """The options that build a RunConfig, shared by train, learner and game."""
    options = [
        click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
                     help="A resolved config.json (as written into a run directory); other "
                          "config options then must not be given."),
        click.option("--profile", type=click.Choice(["quick", "pixels", "paper"]), default="quick",
                     show_default=True, help="Named preset: quick (rays, CPU minutes), pixels "
                                             "(quick's DQN on pixels with the paper's network, "
                                             "CPU hours) or paper (the paper's table; pixels, "
                                             "for a GPU)."),
        click.option("--task", type=click.Choice(TASK_NAMES), help="Task to train on."),
        click.option("--obs", type=click.Choice(["pixels", "rays"]), help="Observation mode."),
        click.option("--seed", type=click.IntRange(min=0, max=2**63 - 1),
                     help="Seed of the whole run."),
        click.option("--frames", type=click.IntRange(min=1), help="Training budget [frames]."),
        click.option("--games", type=click.IntRange(min=1),
                     help="Games feeding the learner (one replay, Ape-X style)."),
        click.option("--async", "async_mode", is_flag=True, default=None,
                     help="Act with the latest weights (faster, not reproducible) instead of the "
                          "deterministic weight schedule."),
        click.option("--set", "settings", multiple=True, metavar="SECTION.FIELD=VALUE",
                     help="Set any config field, e.g. --set learner.dqn.lr=0.0005 --set "
                          "acting.weight_period=1000 (repeatable; applied after the other "
                          "options; VALUE is JSON or a string)."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def resolve_config(config_path, profile, task, obs, seed, frames, games, async_mode,  # type: ignore[no-untyped-def]
                   settings=()):
    from experiment.config import PROFILES, apply_settings, load_config, with_overrides

    overrides = {"env.task": task, "env.obs": obs, "seed": seed, "total_frames": frames,
                 "learner.games": games,
                 "acting.mode": "async" if async_mode else None}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    try:
        if config_path is not None:
            if overrides:
                raise click.UsageError(f"--config cannot be combined with {sorted(overrides)}; "
                                       "use --set")
            return apply_settings(load_config(config_path), settings)
        return apply_settings(with_overrides(PROFILES[profile](), **overrides), settings)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


def default_run_dir(config) -> Path:  # type: ignore[no-untyped-def]
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{config.env.task}-{config.env.obs}-s{config.seed}-{stamp}"


device_option = click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto",
                             show_default=True, help="Where the learner trains.")
progress_option = click.option("--progress/--no-progress", default=True, show_default=True,
                               help="Show a live progress line on stderr.")
resume_option = click.option(
    "--resume", "resume_dir", type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Go on from the newest learner state in this run directory (its config.json is the "
         "config; no config options then).")
def check_backend(ctx, param, value):  # type: ignore[no-untyped-def]
    """A backend name typo is a one-line usage error before anything is written."""
    from learner.backends import BACKENDS  # names only: imports no framework

    if value is not None and value not in BACKENDS:
        raise click.BadParameter(f"unknown backend {value!r}; known backends: "
                                 f"{', '.join(sorted(BACKENDS))}")
    return value


backend_option = click.option("--backend", default=None, callback=check_backend,
                              help="Learner backend (launch.py learner --list-backends; default "
                                   "torch-dqn, or the resumed state's).")


def resumed(resume_dir, config_path, profile, task, obs, seed, frames, games, async_mode,
            run_dir, backend, settings=()):  # type: ignore[no-untyped-def]
    """(config, run_dir, backend) for a --resume, or the usual ones without it."""
    if resume_dir is None:
        config = resolve_config(config_path, profile, task, obs, seed, frames, games, async_mode,
                                settings)
        return config, run_dir or default_run_dir(config), backend or "torch-dqn"
    given = [name for name, v in (("--config", config_path), ("--task", task), ("--obs", obs),
                                  ("--seed", seed), ("--frames", frames), ("--games", games),
                                  ("--async", async_mode), ("--run-dir", run_dir),
                                  ("--set", settings)) if v]
    if given:
        raise click.UsageError(f"--resume takes the run's own config; drop {', '.join(given)}")
    from learner.state import peek

    config = resolve_config(resume_dir / "config.json", "quick", *[None] * 6)
    return config, resume_dir, backend or peek(resume_dir).get("backend") or "torch-dqn"


def fail(message: str) -> None:
    from protocol.progress import end_lines

    from protocol.fields import PRINTABLE_LIMIT, printable

    end_lines()  # a live progress line first ends, so the message gets a line of its own
    # One line, whatever a peer put into it (control characters escaped, length capped).
    click.echo(f"error: {printable(message, 2 * PRINTABLE_LIMIT)}", err=True)
    sys.exit(1)


# ------------------------------------------------------------------------------- security
key_path = click.Path(exists=True, dir_okay=False, path_type=Path)
insecure_option = click.option(
    "--insecure", is_flag=True,
    help="Allow a non-loopback address without CURVE keys (prints a warning): anyone who can "
         "reach the port can join the run and read its weights, unencrypted.")


def build_security(role: str, keys: Path | None, peer: tuple[Path, ...] | Path | None,
                   insecure: bool, peer_option: str):  # type: ignore[no-untyped-def]
    """The Security of a learner (role "bind") or a game ("connect") from its options."""
    from protocol.security import ClientKeys, Security, ServerKeys

    if (keys is None) != (not peer):
        given, missing = ("--keys", peer_option) if keys is not None else (peer_option, "--keys")
        raise click.UsageError(f"{given} needs {missing} too")
    if keys is None:
        return Security(insecure=insecure)
    return Security(ServerKeys(keys, tuple(peer)) if role == "bind" else ClientKeys(keys, peer),
                    insecure=insecure)


@cli.command("config-diff")
@click.argument("first", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.argument("second", type=click.Path(exists=True, dir_okay=False, path_type=Path))
def config_diff(first: Path, second: Path) -> None:
    """The fields in which two config.json files differ (why their config hashes differ)."""
    from experiment.config import config_diff as diff
    from experiment.config import config_hash, load_config

    try:
        a, b = load_config(first), load_config(second)
    except ValueError as exc:
        fail(str(exc))
    lines = diff(a, b)
    click.echo(f"{first}: {config_hash(a)}\n{second}: {config_hash(b)}")
    click.echo("\n".join(lines) if lines else "the same config")


@cli.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("keys"), show_default=True, help="Directory to write the pair into.")
@click.option("--name", required=True, help="Name of the pair, e.g. learner or game-0.")
@click.option("--force", is_flag=True, help="Overwrite an existing pair of that name.")
def keys(out_dir: Path, name: str, force: bool) -> None:
    """Write a CURVE key pair for running across machines: OUT/NAME.key (public, give it to the
    other side) and OUT/NAME.key_secret (secret, mode 0600, stays on this machine)."""
    from protocol.security import write_key_pair

    try:
        public, secret = write_key_pair(out_dir, name, force)
    except (FileExistsError, ValueError) as exc:
        fail(str(exc))
    click.echo(f"public key: {public}   (copy it to the other side)\n"
               f"secret key: {secret}   (mode 0600; keep it on this machine)\n"
               f"as the learner's pair: python launch.py learner --endpoint tcp://0.0.0.0:5555 "
               f"--keys {secret} --allow-keys GAME_KEYS_DIR\n"
               f"                       and each game: --server-key {public}\n"
               f"as a game's pair:      python launch.py game --connect tcp://LEARNER_HOST:5555 "
               f"--keys {secret} --server-key LEARNER.key\n"
               f"                       and the learner: --allow-keys {public} (or its directory)")


@cli.command()
@config_options
@click.option("--run-dir", type=click.Path(file_okay=False, path_type=Path),
              help="Run directory (default: runs/TASK-OBS-sSEED-TIME).")
@click.option("--endpoint", default=None, help="Endpoint the learner binds (default: a free "
                                               "loopback TCP port).")
@device_option
@backend_option
@resume_option
@progress_option
@click.option("--ray", "ray_address", is_flag=False, flag_value="local", default=None,
              metavar="[ADDRESS]", help="Place the games on a Ray cluster (at ADDRESS, or a local "
              "instance): the learner and evaluator run here, each game is a Ray task that "
              "connects back over TCP with the run's CURVE keys. Give --endpoint "
              "tcp://THIS_HOST:PORT for other nodes (default: this node's Ray address).")
def train(config_path, profile, task, obs, seed, frames, games, async_mode, settings, run_dir,
          endpoint, device, backend, resume_dir, progress,
          ray_address) -> None:  # type: ignore[no-untyped-def]
    """Train: a learner, a game and an evaluator as child processes, then evaluate the network.

    With --resume RUN_DIR the learner goes on from its newest state and new game processes go on
    from its count, each with a new episode."""
    from experiment.run import RunFailed, watch_parent
    from experiment.run import train as run_train

    watch_parent()  # a train started by a Ray task ends with that task's worker
    config, run_dir, backend = resumed(resume_dir, config_path, profile, task, obs, seed, frames,
                                       games, async_mode, run_dir, backend, settings)
    click.echo(f"run directory: {run_dir}" + (" (resumed)" if resume_dir else ""))
    ray = None
    if ray_address:
        from experiment.cluster import ClusterError, check_fits, connect, node_address
        from experiment.run import free_endpoint

        try:
            ray = connect(ray_address)
            check_fits(ray, 1.0, 0.0, tasks=config.learner.games, what="game")
        except ClusterError as exc:
            fail(str(exc))
        if endpoint is None:  # a free port on the address the cluster's nodes reach this one at
            port = free_endpoint().rsplit(":", 1)[1]
            endpoint = f"tcp://{node_address(ray)}:{port}"
    try:
        summary = run_train(config, run_dir, device=device, endpoint=endpoint, backend=backend,
                            progress=progress, resume=resume_dir is not None, ray=ray)
    except RunFailed as exc:
        fail(str(exc))
    click.echo(f"trained {summary['frames']:,} frames, {summary['updates']:,} updates, "
               f"{summary['episodes']:,} episodes in {summary['seconds']:.0f} s")
    if "eval" in summary:
        ev = summary["eval"]
        click.echo(f"greedy evaluation: {ev['success_rate']:.0%} success over {ev['episodes']} "
                   f"episodes on the {ev['task']} task (mean return {ev['mean_return']:.1f}); "
                   f"network: {run_dir / summary['final_checkpoint']}")


@cli.command()
@config_options
@click.option("--run-dir", type=click.Path(file_okay=False, path_type=Path),
              help="Run directory (default: runs/TASK-OBS-sSEED-TIME).")
@click.option("--endpoint", default="tcp://127.0.0.1:5555", show_default=True,
              help="ZeroMQ endpoint to bind.")
@device_option
@backend_option
@resume_option
@click.option("--list-backends", is_flag=True, help="List the learner backends and exit.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="torch threads (1 where game and learner share two cores).")
@click.option("--keys", "keys_file", type=key_path,
              help="The learner's secret key (NAME.key_secret from `launch.py keys`): serve CURVE, "
                   "encrypted, and admit only the games of --allow-keys.")
@click.option("--allow-keys", multiple=True,
              type=click.Path(exists=True, path_type=Path),
              help="A game's public key file (NAME.key), or a directory whose every *.key is "
                   "allowed; repeatable. Required with --keys.")
@insecure_option
@progress_option
def learner(config_path, profile, task, obs, seed, frames, games, async_mode, settings, run_dir,
            endpoint, device, backend, resume_dir, list_backends, threads, keys_file, allow_keys,
            insecure, progress) -> None:  # type: ignore[no-untyped-def]
    """Start the learner process: bind, wait for a game, train, write the run directory."""
    from experiment.run import run_learner, watch_parent
    from learner.backends import BACKENDS
    from learner.server import LearnerStopped

    if list_backends:
        for name, target in sorted(BACKENDS.items()):
            click.echo(f"{name:12s} {target}")
        return
    config, run_dir, backend = resumed(resume_dir, config_path, profile, task, obs, seed, frames,
                                       games, async_mode, run_dir, backend, settings)
    if backend not in BACKENDS:
        raise click.BadParameter(f"unknown backend {backend!r}; known backends: "
                                 f"{', '.join(sorted(BACKENDS))}", param_hint="--backend")

    from protocol.security import check

    watch_parent()
    security = build_security("bind", keys_file, allow_keys, insecure, "--allow-keys")
    try:
        check(endpoint, security, "bind")  # before the slow start-up
    except ValueError as exc:
        fail(f"learner: {exc}")
    import zmq

    def listening(bound: str) -> None:
        click.echo(f"learner: run directory {run_dir}, listening on {bound}"
                   f"{' (CURVE)' if security.keys else ''}", err=True)

    try:
        summary = run_learner(config, run_dir, endpoint, device=device, backend=backend,
                              threads=threads, progress=progress, security=security,
                              resume=resume_dir is not None, listening=listening)
        click.echo(f"learner: {summary['frames']:,} frames, {summary['updates']:,} updates; "
                   f"network: {run_dir / summary['final_checkpoint']}", err=True)
    except zmq.ZMQError as exc:
        fail(f"learner: cannot listen on {endpoint}: {exc.strerror} (another learner there? "
             "choose another --endpoint)")
    except LearnerStopped as exc:
        fail(f"learner: {exc}")
    except KeyboardInterrupt:
        fail("learner: interrupted")
    except ValueError as exc:
        fail(f"learner: {exc}")
    except OSError as exc:  # a log or checkpoint write: a full disk, EMFILE, ...
        from protocol.checkpoint import disk_fault

        fail(f"learner: {disk_fault(Path(exc.filename or run_dir), exc)}; the newest state in "
             f"{run_dir / 'state'} is intact")


@cli.command()
@config_options
@click.option("--connect", default="tcp://127.0.0.1:5555", show_default=True,
              help="The learner's endpoint.")
@click.option("--index", type=click.IntRange(min=0), default=0, show_default=True,
              help="This game's number in a run with several games: its id is game-INDEX and "
                   "its seed is derived from the run's seed and INDEX.")
@click.option("--record-dir", type=click.Path(file_okay=False, path_type=Path),
              help="Record episodes for replays into this run directory (recordings/).")
@click.option("--record-every", type=click.IntRange(min=1), default=100, show_default=True,
              help="Record every N-th training episode.")
@click.option("--keys", "keys_file", type=key_path,
              help="This game's secret key (NAME.key_secret from `launch.py keys`): connect with "
                   "CURVE, encrypted; its NAME.key must be in the learner's --allow-keys.")
@click.option("--server-key", type=key_path,
              help="The learner's public key (NAME.key). Required with --keys.")
@insecure_option
@progress_option
def game(config_path, profile, task, obs, seed, frames, games, async_mode, settings, connect, index,
         record_dir, record_every, keys_file, server_key, insecure,
         progress) -> None:  # type: ignore[no-untyped-def]
    """Start the game process: play, stream transitions to the learner, act with its weights."""
    from experiment.run import run_game, watch_parent
    from protocol.fields import ProtocolError
    from protocol.transport import PeerTimeout, RemoteError

    watch_parent()
    config = resolve_config(config_path, profile, task, obs, seed, frames, games, async_mode,
                            settings)
    security = build_security("connect", keys_file, server_key, insecure, "--server-key")
    try:
        summary = run_game(config, connect, index=index, progress=progress,
                           record_dir=record_dir, record_every=record_every, security=security)
    except (PeerTimeout, RemoteError, RuntimeError, ValueError, ProtocolError) as exc:
        fail(f"game: {exc}")
    except KeyboardInterrupt:
        fail("game: interrupted")
    click.echo(f"game: {summary['frames']:,} frames, {summary['episodes']:,} episodes in "
               f"{summary['seconds']:.0f} s; reconnected {summary['reconnects']} time(s), "
               f"{summary['resent']:,} transitions sent again", err=True)


@cli.command()
@click.argument("checkpoint", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--task", type=click.Choice(TASK_NAMES), default="source",
              show_default=True, help="Task to evaluate on.")
@click.option("--episodes", type=click.IntRange(min=1), default=100, show_default=True,
              help="Greedy episodes.")
@click.option("--seed", type=click.IntRange(min=0), default=1_000_003, show_default=True,
              help="Seed of the evaluation layouts.")
@click.option("--n-rays", type=click.IntRange(min=4), default=24, show_default=True,
              help="Rays, for a rays network.")
def evaluate(checkpoint, task, episodes, seed, n_rays) -> None:  # type: ignore[no-untyped-def]
    """Run greedy episodes with a saved network (numpy only) and print the success rate."""
    from experiment.evaluate import evaluate as run_evaluate
    from protocol.checkpoint import CheckpointError

    try:
        result = run_evaluate(checkpoint, task=task, episodes=episodes, seed=seed, n_rays=n_rays)
    except CheckpointError as exc:
        fail(str(exc))
    click.echo(f"{result['success_rate']:.0%} success over {episodes} greedy episodes on the "
               f"{task} task; mean return {result['mean_return']:.1f}, mean length "
               f"{result['mean_length']:.1f}; outcomes {result['outcomes']}")


@cli.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--follow/--no-follow", default=True, show_default=True,
              help="Wait for the learner's snapshots until it finishes (else: evaluate what is "
                   "there and exit).")
@click.option("--idle-timeout", type=click.FloatRange(min=0), default=600.0, show_default=True,
              help="[s] give up when no snapshot comes and the learner has not finished (0: "
                   "never).")
@click.option("--nice", "niceness", type=click.IntRange(0, 19), default=0, show_default=True,
              help="Lower this process's CPU priority by this much (train uses 10).")
def evaluator(run_dir: Path, follow: bool, idle_timeout: float, niceness: int) -> None:
    """Evaluate a run's weights at its evaluation points (RUN_DIR/eval/) into RUN_DIR/eval.jsonl
    and keep the best in checkpoints/best.safetensors. train starts one; by hand, start it beside
    a learner started with the run's config."""
    from experiment.config import load_config
    from experiment.evaluator import Evaluator
    from experiment.run import watch_parent
    from protocol.checkpoint import CheckpointError

    watch_parent()
    if niceness:
        os.nice(niceness)
    try:
        config = load_config(run_dir / "config.json")
        evaluator = Evaluator.of(config, run_dir)
        points = evaluator.run(follow=follow, idle_timeout=idle_timeout)
    except (ValueError, CheckpointError, TimeoutError) as exc:
        fail(f"evaluator: {exc}")
    except KeyboardInterrupt:
        fail("evaluator: interrupted")
    if points:
        best = evaluator.best
        kept = "" if best is None else (f", best {best['success_rate']:.0%} at "
                                        f"{best['frame']:,} ({run_dir / 'checkpoints' / 'best.safetensors'})")
        click.echo(f"evaluator: {len(points)} points in {run_dir / 'eval.jsonl'}; last "
                   f"{points[-1]['success_rate']:.0%} at {points[-1]['frame']:,} frames{kept}",
                   err=True)


@cli.command()
@click.argument("run_dirs", nargs=-1, required=True,
                type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("curve.png"),
              show_default=True, help="Picture to write (.png, .pdf or .svg).")
@click.option("--label", "labels", multiple=True,
              help="Legend label of each run, in order (default: the directory's name).")
@click.option("--smooth", type=click.FloatRange(0.001, 0.5), default=0.02, show_default=True,
              help="Width of the training-return smoothing window, as a fraction of the run's "
                   "frames.")
def plot(run_dirs: tuple[Path, ...], out: Path, labels: tuple[str, ...], smooth: float) -> None:
    """Training return (per episode and smoothed) and evaluation success against frames, for one
    run or several overlaid."""
    from experiment.curves import plot_runs

    if labels and len(labels) != len(run_dirs):
        raise click.UsageError(f"{len(labels)} --label for {len(run_dirs)} run directories")
    try:
        plot_runs(list(run_dirs), out, list(labels) or None, smooth)
    except ValueError as exc:
        fail(str(exc))
    click.echo(f"wrote {out}")


@cli.command()
@click.option("--task", type=click.Choice(TASK_NAMES), default="source", show_default=True,
              help="Which task to play.")
@click.option("--obs", type=click.Choice(["pixels", "rays"]), default="rays", show_default=True,
              help="Observation mode.")
@click.option("--episodes", type=click.IntRange(min=1), default=5, show_default=True,
              help="Episodes to play.")
@click.option("--seed", type=click.IntRange(min=0, max=2**63 - 1), default=0, show_default=True,
              help="Seed of layouts and actions.")
def demo(task: str, obs: str, episodes: int, seed: int) -> None:
    """Play a few episodes with uniformly random actions and print their outcomes."""
    import numpy as np

    from game.env import CollisionAvoidanceEnv

    env = CollisionAvoidanceEnv(task, obs)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            env.reset()
        total, done, info = 0.0, False, {}
        while not done:
            _, reward, terminated, truncated, info = env.step(int(rng.integers(7)))
            total += reward
            done = terminated or truncated
        what = info["outcome"] + (f" ({info['collided_with']})" if info["collided_with"] else "")
        click.echo(f"episode {episode}: {what:20s} steps {info['steps']:4d}  return {total:8.1f}")


@cli.command()
@click.option("--profile", type=click.Choice(["quick", "smoke", "pixels", "paper"]),
              default="quick", show_default=True,
              help="quick: rays, frame counts scaled by 0.015, 3 experts, 10 seeds on the target "
                   "task and 10 on the clutter task (numpy-dqn), about 66 min on 2 cores; smoke: "
                   "the same schedules, 1 expert, 2 seeds, target task only, 7 min; pixels: the "
                   "quick schedules on pixels with the paper's network, 1 expert, 3 seeds "
                   "(torch-dqn), about 3 h on 2 cores; paper: the paper's table, for a GPU and "
                   "days. Each is a spec file, experiment/specs/PROFILE.toml.")
@click.option("--spec", "spec_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Run the experiment of this spec file (TOML: copy one of experiment/specs/ and "
                   "edit it) instead of --profile's.")
@click.option("--out", "exp_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Experiment directory (default: runs/experiment-PROFILE).")
@click.option("--seeds", type=click.IntRange(min=1), help="Seeds per configuration "
                                                          "(default: the profile's).")
@click.option("--parallel", type=click.IntRange(min=1), default=None,
              help="Runs at once (each is a game and a learner process)  [default: 2; with "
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
def experiment(profile, spec_path, exp_dir, seeds, parallel, ray_address, cpus_per_run,
               gpus_per_run, expert, student_init, print_commands, backend, settings,
               progress) -> None:  # type: ignore[no-untyped-def]
    """The paper's experiment: the source-task experts, then bootstrap, copy expert and ε_T-greedy
    with four transfer periods on the target task (and the profile's sensitivity tasks), then
    the report. Rerun to resume."""
    from dataclasses import replace

    from experiment.config import apply_settings
    from experiment.experiment import PROFILES, ExperimentRefused, run_experiment
    from protocol.checkpoint import CheckpointError

    if spec_path is not None:
        from experiment.experiment import profile_from_spec
        from experiment.spec import SpecError

        try:
            chosen = profile_from_spec(spec_path)
        except SpecError as exc:
            fail(str(exc))
        profile = spec_path.stem  # runs/experiment-STEM: never a shipped profile's directory
    else:
        chosen = PROFILES[profile]
    exp_dir = exp_dir or Path("runs") / f"experiment-{profile}"
    if settings:
        try:
            chosen = replace(chosen, base=apply_settings(chosen.base, settings))
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--set") from None
    on_ray = None
    if ray_address and not print_commands:
        from experiment.cluster import (
            ClusterError, check_fits, check_resources, cluster_slots, connect,
        )
        from experiment.experiment import OnRay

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
    from experiment.report import ReportRefused, write_report

    click.echo("report: analysing the runs and simulating the decision rules' error rates "
               "(about a minute) ...")
    try:
        path = write_report(exp_dir, resamples=resamples, out_dir=out, force=force)
    except (FileNotFoundError, ReportRefused) as exc:
        fail(str(exc))
    click.echo(f"report: {path}")


@cli.command()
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


@cli.group()
def conformance() -> None:
    """Check a learner or a game endpoint (yours, in any language) against the protocol."""


@conformance.command("learner")
@click.option("--endpoint", default="tcp://127.0.0.1:5555", show_default=True,
              help="The learner's endpoint.")
@click.option("--config", "config_path", required=True,
              type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="The config.json the learner was started with.")
def conformance_learner(endpoint: str, config_path: Path) -> None:
    """Drive the learner at ENDPOINT as a scripted game and print each check."""
    from experiment.config import config_hash, load_config
    from game.client import env_spec
    from protocol.conformance import check_learner

    config = load_config(config_path)
    try:
        checks = check_learner(endpoint, env_spec(config.env), config_hash(config),
                               mode=config.acting.mode, games=config.learner.games)
    except ValueError as exc:  # e.g. a non-loopback endpoint (protocol/security.py)
        fail(f"conformance: {exc}")
    _print_checks(checks)


@conformance.command("game")
@click.option("--endpoint", default="tcp://127.0.0.1:5555", show_default=True,
              help="The endpoint to bind; start the game with --connect to it.")
@click.option("--config", "config_path", required=True,
              type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="The config.json the game is started with.")
def conformance_game(endpoint: str, config_path: Path) -> None:
    """Act as a scripted learner on ENDPOINT and check the game that connects."""
    from experiment.config import load_config
    from game.client import env_spec
    from protocol.conformance import check_game

    config = load_config(config_path)
    try:
        checks = check_game(endpoint, env_spec(config.env), config.acting.weight_period,
                            config.acting.weight_lag, config.total_frames,
                            mode=config.acting.mode)
    except ValueError as exc:
        fail(f"conformance: {exc}")
    _print_checks(checks)


def _print_checks(checks) -> None:  # type: ignore[no-untyped-def]
    from protocol.conformance import format_checks

    click.echo(format_checks(checks))
    if not all(c.passed for c in checks):
        sys.exit(1)


@cli.group()
def bench() -> None:
    """Benchmarks that print figures (medians of several runs), not pass/fail tests."""


@bench.command("env")
@click.option("--steps", type=click.IntRange(min=100), default=20_000, show_default=True,
              help="Steps per run.")
@click.option("--repeats", type=click.IntRange(min=1), default=5, show_default=True,
              help="Runs per configuration; the median is reported.")
def bench_env(steps: int, repeats: int) -> None:
    """Environment steps per second on one core, pixels and rays, source and target."""
    from benchmarks.env_speed import main

    main(steps, repeats)


@bench.command("learner")
@click.option("--repeats", type=click.IntRange(min=1), default=5, show_default=True)
@device_option
def bench_learner(repeats: int, device: str) -> None:
    """Learner updates/s at batch 32 against a minimal torch loop (ratio)."""
    from benchmarks.learner_speed import main

    main(repeats, "cpu" if device == "auto" else device)


@bench.command("pixels")
@click.option("--updates", type=click.IntRange(min=5), default=30, show_default=True,
              help="Updates per run.")
@click.option("--repeats", type=click.IntRange(min=1), default=3, show_default=True)
def bench_pixels(updates: int, repeats: int) -> None:
    """What a pixel update costs on the CPU and what each lever buys: network, memory format,
    bf16, threads against runs, replay sampling."""
    from benchmarks.pixel_speed import main

    main(updates, repeats)


@bench.command("protocol")
@click.option("--frames", type=click.IntRange(min=1000), default=100_000, show_default=True)
@click.option("--repeats", type=click.IntRange(min=1), default=5, show_default=True)
def bench_protocol(frames: int, repeats: int) -> None:
    """Pixel transitions/s between two processes over TCP loopback."""
    from benchmarks.protocol_speed import main

    main(frames, repeats)


@bench.command("pipeline")
@click.option("--frames", type=click.IntRange(min=10_000), default=30_000, show_default=True)
@click.option("--repeats", type=click.IntRange(min=1), default=3, show_default=True)
@click.option("--profile", type=click.Choice(["quick", "pixels"]), default="quick",
              show_default=True, help="quick (rays) or pixels (the paper's network).")
def bench_pipeline(frames: int, repeats: int, profile: str) -> None:
    """End-to-end frames/s of train over the slower stage's standalone rate, and the game's
    frames/s over the learner's."""
    from benchmarks.pipeline import main

    try:
        main(frames, repeats, profile)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--frames") from None


@bench.command("eval")
@click.option("--frames", type=click.IntRange(min=10_000), default=30_000, show_default=True)
@click.option("--repeats", type=click.IntRange(min=1), default=3, show_default=True,
              help="Pairs of runs (evaluation on, off).")
@click.option("--backend", default="torch-dqn", show_default=True, help="Learner backend.")
def bench_eval(frames: int, repeats: int, backend: str) -> None:
    """train's frames/s with the evaluator on against off, alternating (target: cost <= 10%)."""
    from benchmarks.eval_cost import main

    main(frames, repeats, backend)


@bench.command("stability")
@click.option("--seeds", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--frames", type=click.IntRange(min=1), default=60_000, show_default=True)
@click.option("--backend", default="numpy-dqn", show_default=True, help="Learner backend.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Directory of the runs (default runs/stability-BACKEND-FRAMES).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Change a config field by its dotted path (VALUE as JSON), repeatable.")
@click.option("--train/--no-train", default=True, show_default=True,
              help="Train the missing seeds first (else only read the curves in --out).")
def bench_stability(seeds: int, frames: int, backend: str, out: Path | None,
                    sets: tuple[str, ...], train: bool) -> None:
    """Train seeds of the quick profile and summarise their evaluation curves (does learning
    hold?)."""
    from benchmarks.stability import main

    out = out or Path("runs") / f"stability-{backend}-{frames}"
    try:
        main(out, seeds, frames, backend, sets, train)
    except ValueError as exc:
        fail(str(exc))


@bench.command("replay")
def bench_replay() -> None:
    """Bytes per stored pixel transition in replay at the paper's capacity."""
    from benchmarks.replay_memory import main

    main()


@bench.command("games")
@click.option("--frames", type=click.IntRange(min=10_000), default=30_000, show_default=True)
@click.option("--repeats", type=click.IntRange(min=1), default=3, show_default=True)
def bench_games(frames: int, repeats: int) -> None:
    """Total frames/s with 2 rays games against 1; pixel bytes per transition on the wire."""
    from benchmarks.many_games import main

    main(frames, repeats)


@bench.command("state")
@click.option("--repeats", type=click.IntRange(min=1), default=3, show_default=True)
def bench_state(repeats: int) -> None:
    """Size and write/read seconds of a learner state with a full replay, rays and pixels."""
    from benchmarks.state_speed import main

    main(repeats)


@bench.command("soak")
@click.option("--frames", type=click.IntRange(min=60_000), default=500_000, show_default=True)
@click.option("--backend", default="torch-dqn", show_default=True)
@click.option("--run-dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("runs/soak"), show_default=True)
@click.option("--interval", type=click.FloatRange(min=0.5), default=5.0, show_default=True,
              help="[s] between memory samples.")
def bench_soak(frames: int, backend: str, run_dir: Path, interval: float) -> None:
    """Resident memory of a long quick-profile train run: start, replay full, end, slope."""
    from benchmarks.soak import main

    main(frames, backend, run_dir, interval)


@bench.command("video")
@click.option("--repeats", type=click.IntRange(min=1), default=5, show_default=True)
def bench_video(repeats: int) -> None:
    """Seconds to render and encode a 300-step episode to MP4."""
    from game.video import benchmark

    result = benchmark(300, repeats)
    click.echo(f"300-step episode to MP4 ({result['frames']} frames): median "
               f"{result['render_encode_seconds']:.2f} s render + encode, "
               f"{result['render_seconds']:.2f} s render alone "
               f"({'meets' if result['render_encode_seconds'] <= 3 else 'MISSES'} target 3 s)")


def _register() -> None:
    from experiment.replay import replay

    cli.add_command(replay)


_register()

if __name__ == "__main__":
    cli()

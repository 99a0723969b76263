#!/usr/bin/env python
"""The command line of the project: ``python launch.py --help`` lists every command.

This file declares the commands of a run's processes (``train``, ``learner``, ``game``,
``evaluator``) and two small tools (``keys``, ``config-diff``); the other commands are declared
beside their work and added at the end: ``evaluate``, ``plot`` and ``demo``
(``experiment/tools.py``), ``bench`` (``benchmarks/cli.py``), ``replay``
(``experiment/runs/video.py``), ``experiment``, ``report``, ``ablation`` and ``conformance``
(``experiment/commands.py``). The options several commands share, and how a command fails, are in
``experiment/options.py``; what the config options resolve to, and the process settings a command
hands on, in ``experiment/runs/settings.py``. A command imports its work only when it runs, so
``--help`` and a game process load no learner framework.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

# One BLAS thread per process: a game and a learner share two cores, and numpy's default of one
# thread per core collapses when they are busy (numpy reads this when it is first imported).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import click  # noqa: E402

from benchmarks.cli import bench  # noqa: E402
from experiment.commands import ablation, conformance, experiment, report  # noqa: E402
from experiment.options import (  # noqa: E402
    Commands, backend_option, build_security, config_options, device_option, fail,
    game_refused, insecure_option, key_path, no_auth_option, portable_kernels_option,
    progress_option, resolve, resume_option, run_dir_option, warn_unauthenticated,
)
from experiment.runs.video import replay  # noqa: E402
from experiment.tools import demo, evaluate, plot  # noqa: E402
from experiment.watch import watch  # noqa: E402
from experiment.runs.settings import ConfigChoice, ProcessSettings  # noqa: E402
from protocol.fields import DEFAULT_ENDPOINT  # noqa: E402


@click.group(cls=Commands, context_settings={"help_option_names": ["-h", "--help"]})
def cli() -> None:
    """Transfer reinforcement learning for collision avoidance (Liu and Jin), split into a game
    process and a learner process."""


@cli.command("config-diff", short_help="The fields in which two config.json files differ.")
@click.argument("first", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.argument("second", type=click.Path(exists=True, dir_okay=False, path_type=Path))
def config_diff(first: Path, second: Path) -> None:
    """The fields in which two config.json files differ (why their config hashes differ)."""
    from experiment.design.config import config_diff as diff
    from experiment.design.config import config_hash, load_config

    try:
        a, b = load_config(first), load_config(second)
    except ValueError as exc:
        fail(str(exc))
    lines = diff(a, b)
    click.echo(f"{first}: {config_hash(a)}\n{second}: {config_hash(b)}")
    click.echo("\n".join(lines) if lines else "the same config")


@cli.command(short_help="Write a CURVE key pair for running across machines.")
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


@cli.command(short_help="Train one run: learner, game(s) and evaluator.")
@config_options
@run_dir_option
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
@portable_kernels_option
def train(choice: ConfigChoice, run_dir: Path | None, endpoint: str | None, device: str,
          backend: str | None, resume_dir: Path | None, progress: bool,
          ray_address: str | None) -> None:
    """Train: a learner, a game and an evaluator as child processes, then evaluate the network.

    With --resume RUN_DIR the learner goes on from its newest state and new game processes go on
    from its count, each with a new episode."""
    from experiment.runs.run import RunFailed, watch_parent
    from experiment.runs.run import train as run_train

    watch_parent()  # a train started by a Ray task ends with that task's worker
    config, run_dir, backend = resolve(choice, resume_dir, run_dir, backend)
    click.echo(f"run directory: {run_dir}" + (" (resumed)" if resume_dir else ""))
    games_on_ray = None
    if ray_address:
        from experiment.runs.cluster import (
            ClusterError, check_fits, connect, node_address, start_game,
        )
        from experiment.runs.run import free_endpoint

        try:
            ray = connect(ray_address)
            check_fits(ray, 1.0, 0.0, tasks=config.learner.games, what="game")
        except ClusterError as exc:
            fail(str(exc))
        if endpoint is None:  # a free port on the address the cluster's nodes reach this one at
            port = free_endpoint().rsplit(":", 1)[1]
            endpoint = f"tcp://{node_address(ray)}:{port}"
        games_on_ray = functools.partial(start_game, ray)
    settings = ProcessSettings(endpoint=endpoint, device=device, backend=backend,
                               progress=progress)
    try:
        summary = run_train(config, run_dir, settings, resume=resume_dir is not None,
                            start_game=games_on_ray)
    except RunFailed as exc:
        fail(str(exc))
    from experiment.analysis.headline import train_headline

    click.echo("\n".join(train_headline(summary, run_dir)))


@cli.command(short_help="Start the learner process (by hand).")
@config_options
@run_dir_option
@click.option("--endpoint", default=DEFAULT_ENDPOINT, show_default=True,
              help="ZeroMQ endpoint to bind.")
@device_option
@backend_option
@resume_option
@click.option("--list-backends", is_flag=True, help="List the learner backends and exit.")
@click.option("--threads", type=click.IntRange(min=1), default=ProcessSettings.threads,
              show_default=True,
              help="torch threads (1 where game and learner share two cores).")
@click.option("--keys", "keys_file", type=key_path,
              help="The learner's secret key (NAME.key_secret from `launch.py keys`): serve CURVE, "
                   "encrypted, and admit only the games of --allow-keys.")
@click.option("--allow-keys", multiple=True,
              type=click.Path(exists=True, path_type=Path),
              help="A game's public key file (NAME.key), or a directory whose every *.key is "
                   "allowed; repeatable. Required with --keys.")
@insecure_option
@no_auth_option
@progress_option
@portable_kernels_option
def learner(choice: ConfigChoice, run_dir: Path | None, endpoint: str, device: str,
            backend: str | None, resume_dir: Path | None, list_backends: bool, threads: int,
            keys_file: Path | None, allow_keys: tuple[Path, ...], insecure: bool, no_auth: bool,
            progress: bool) -> None:
    """Start the learner process: bind, wait for a game, train, write the run directory.

    Without --keys it makes the run's own CURVE keys in RUN_DIR/keys, as train does, and admits
    only the games holding them (a game started with --config RUN_DIR/config.json, --run-dir
    RUN_DIR or --record-dir RUN_DIR finds its key there)."""
    from experiment.runs.run import run_learner, watch_parent
    from learner.backends import BACKENDS, DEFAULT_BACKEND, DESCRIPTIONS
    from learner.lock import RunLocked
    from learner.server import LearnerStopped

    if list_backends:
        for name in sorted(BACKENDS):
            default = " (the default)" if name == DEFAULT_BACKEND else ""
            click.echo(f"{name:12s} {DESCRIPTIONS.get(name, '')}{default}")
        return
    config, run_dir, backend = resolve(choice, resume_dir, run_dir, backend)
    if backend not in BACKENDS:  # a resumed state's, which check_backend has not seen
        raise click.BadParameter(f"unknown backend {backend!r}; known backends: "
                                 f"{', '.join(sorted(BACKENDS))}", param_hint="--backend")

    from protocol.security import check

    watch_parent()
    security = build_security("bind", keys_file, allow_keys, insecure, "--allow-keys")
    own_keys = keys_file is None and not (insecure or no_auth)
    try:
        # Before the slow start-up. The run's own keys serve loopback; beyond it, keys are given
        # (--keys) as before, so that they can be copied to the games' machines.
        check(endpoint, security, "bind")
    except ValueError as exc:
        fail(f"learner: {exc}")
    if security.keys is None and not own_keys:
        warn_unauthenticated("learner")
    import zmq

    def listening(bound: str) -> None:
        how = f" (CURVE, the run's keys in {run_dir / 'keys'})" if own_keys else \
            " (CURVE)" if security.keys else ""
        click.echo(f"learner: run directory {run_dir}, listening on {bound}{how}", err=True)

    settings = ProcessSettings(endpoint=endpoint, device=device, backend=backend,
                               threads=threads, progress=progress, security=security,
                               own_keys=own_keys)
    try:
        summary = run_learner(config, run_dir, settings, resume=resume_dir is not None,
                              listening=listening)
    except zmq.ZMQError as exc:
        import errno

        hint = "raise the limit on open files (ulimit -n)" if exc.errno == errno.EMFILE else \
            "another learner there? choose another --endpoint"
        fail(f"learner: cannot listen on {endpoint}: {exc.strerror} ({hint})")
    except (LearnerStopped, RunLocked) as exc:
        fail(f"learner: {exc}")
    except KeyboardInterrupt:
        fail("learner: interrupted")
    except ValueError as exc:
        fail(f"learner: {exc}")
    except OSError as exc:  # a log or checkpoint write: a full disk, EMFILE, ...
        from protocol.checkpoint import disk_fault

        fail(f"learner: {disk_fault(Path(exc.filename or run_dir), exc)}; the newest state in "
             f"{run_dir / 'state'} is intact")
    if not summary.get("complete", True):  # a truncated run never ends with exit 0
        fail(f"learner: the run is incomplete: {summary['incomplete']} (learner_summary.json "
             f"says so); go on with {summary['resume']}")
    click.echo(f"learner: {summary['frames']:,} frames, {summary['updates']:,} updates; "
               f"network: {run_dir / summary['final_checkpoint']}", err=True)


@cli.command(short_help="Start the game process (by hand).")
@config_options
@click.option("--connect", default=DEFAULT_ENDPOINT, show_default=True,
              help="The learner's endpoint.")
@click.option("--index", type=click.IntRange(min=0), default=0, show_default=True,
              help="This game's number in a run with several games: its id is game-INDEX and "
                   "its seed is derived from the run's seed and INDEX.")
@click.option("--record-dir", type=click.Path(file_okay=False, path_type=Path),
              help="Record episodes for replays into this run directory (recordings/).")
@click.option("--record-every", type=click.IntRange(min=1),
              default=ProcessSettings.record_every, show_default=True,
              help="Record every N-th training episode.")
@click.option("--keys", "keys_file", type=key_path,
              help="This game's secret key (NAME.key_secret from `launch.py keys`): connect with "
                   "CURVE, encrypted; its NAME.key must be in the learner's --allow-keys.")
@click.option("--server-key", type=key_path,
              help="The learner's public key (NAME.key). Required with --keys.")
@click.option("--run-dir", "keys_run_dir", type=click.Path(file_okay=False, path_type=Path),
              help="The learner's run directory, whose keys/ hold this game's key (default: the "
                   "directory of --config RUN_DIR/config.json, or --record-dir).")
@insecure_option
@no_auth_option
@progress_option
def game(choice: ConfigChoice, connect: str, index: int, record_dir: Path | None,
         record_every: int, keys_file: Path | None, server_key: Path | None,
         keys_run_dir: Path | None, insecure: bool, no_auth: bool, progress: bool) -> None:
    """Start the game process: play, stream transitions to the learner, act with its weights.

    Without --keys it connects with the run's own keys: game-INDEX's in RUN_DIR/keys, made by
    the learner (waiting up to five minutes for a learner that is starting)."""
    from experiment.runs.keys import KEYS_DIR, KEYS_WAIT, game_keys
    from experiment.runs.run import run_game, watch_parent
    from protocol.fields import ProtocolError
    import zmq

    from protocol.security import Security
    from protocol.transport import PeerTimeout, RemoteError

    watch_parent()
    config = resolve(choice)[0]
    security = build_security("connect", keys_file, server_key, insecure, "--server-key")
    if keys_file is None and not (insecure or no_auth):
        run_dir = keys_run_dir or record_dir or (choice.config_path.parent
                                                 if choice.config_path else None)
        if run_dir is None:
            fail("game: which run? give --run-dir RUN_DIR (the learner's, whose keys/ hold this "
                 "game's key) or --config RUN_DIR/config.json; or --keys/--server-key; or "
                 "--no-authentication to go without keys")
        if not (run_dir / KEYS_DIR / f"game-{index}.key_secret").is_file():
            click.echo(f"game: waiting up to {KEYS_WAIT:g} s for the learner's keys in "
                       f"{run_dir / KEYS_DIR}", err=True)
        try:
            security = Security(game_keys(run_dir, index))
        except ValueError as exc:
            fail(f"game: {exc}")
    elif security.keys is None:
        warn_unauthenticated("game")
    settings = ProcessSettings(endpoint=connect, progress=progress, record_dir=record_dir,
                               record_every=record_every, security=security)
    try:
        summary = run_game(config, index=index, settings=settings)
    except (PeerTimeout, RemoteError, RuntimeError, ValueError, ProtocolError) as exc:
        fail(game_refused(exc, config))
    except zmq.ZMQError as exc:  # an endpoint the system refuses (no such ipc directory, ...)
        fail(f"game: cannot connect to {connect}: {exc.strerror}")
    except KeyboardInterrupt:
        fail("game: interrupted")
    click.echo(f"game: {summary['frames']:,} frames, {summary['episodes']:,} episodes in "
               f"{summary['seconds']:.0f} s; reconnected {summary['reconnects']} time(s), "
               f"{summary['resent']:,} transitions sent again", err=True)


@cli.command(short_help="Evaluate a run's weights at its evaluation points.")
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
    from experiment.design.config import load_config
    from experiment.runs.evaluator import Evaluator
    from experiment.runs.run import watch_parent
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
        from experiment.analysis.holding import fall, holding

        click.echo(f"evaluator: {len(points)} points in {run_dir / 'eval.jsonl'}; last "
                   f"{points[-1]['success_rate']:.0%} at {points[-1]['frame']:,} frames{kept}; "
                   f"{fall(holding(points))}", err=True)


cli.add_command(bench)  # benchmarks/cli.py
cli.add_command(conformance)  # experiment/commands.py
cli.add_command(experiment)
cli.add_command(report)
cli.add_command(ablation)  # experiment/commands.py
cli.add_command(replay)  # experiment/runs/video.py
cli.add_command(evaluate)  # experiment/tools.py
cli.add_command(plot)
cli.add_command(demo)
cli.add_command(watch)  # experiment/watch.py


if __name__ == "__main__":
    cli()

"""``launch.py bench``: the benchmarks, each a command that prints figures (medians of several
runs), not a pass or a fail. Each command imports its benchmark module only when it runs; the
figures they gave are in the README."""

from __future__ import annotations

from pathlib import Path

import click

from experiment.options import device_option, fail
from learner.backends import DEFAULT_BACKEND


@click.group(short_help="Benchmarks that print figures (medians of several runs).")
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
    """Learner updates/s at batch 32 against a minimal torch loop (ratio), and how near its
    arithmetic each update runs (fraction of its own GEMMs' rate)."""
    from benchmarks import update_limit
    from benchmarks.learner_speed import main

    chosen = "cpu" if device == "auto" else device  # the CPU figure unless told cuda
    main(repeats, chosen)
    update_limit.main(repeats, chosen)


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
@click.option("--rates/--no-rates", default=True, show_default=True,
              help="The frames/s figures (else only the busy tables).")
@click.option("--busy", "at_once", type=click.IntRange(min=1), multiple=True, default=(1, 2),
              show_default=True, help="Busy time per process of this many quick train runs "
              "started at once (repeatable).")
@click.option("--backend", default="numpy-dqn", show_default=True,
              help="Learner backend of the busy runs (the quick experiment's).")
def bench_pipeline(frames: int, repeats: int, profile: str, rates: bool,
                   at_once: tuple[int, ...], backend: str) -> None:
    """End-to-end frames/s of train over the slower stage's standalone rate, the game's
    frames/s over the learner's, and busy time per process (CPU s over wall s) of quick runs
    alone and at once."""
    from benchmarks.pipeline import main

    if rates:
        try:
            main(frames, repeats, profile)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--frames") from None
    if at_once:
        from benchmarks.busy import main as busy

        try:
            busy(frames, list(at_once), backend)
        except RuntimeError as exc:
            fail(str(exc))


@bench.command("eval")
@click.option("--frames", type=click.IntRange(min=10_000), default=30_000, show_default=True)
@click.option("--repeats", type=click.IntRange(min=1), default=None,
              help="Pairs of runs (evaluation on, off; with --point: one at a time, in batches) "
                   "[default: 3; with --point 7].")
@click.option("--backend", default=DEFAULT_BACKEND, show_default=True, help="Learner backend.")
@click.option("--point", is_flag=True,
              help="CPU seconds per evaluation point instead, one episode at a time against in "
                   "batches (target: <= 1/4), on the source and target task.")
@click.option("--checkpoint", type=click.Path(dir_okay=False, exists=True, path_type=Path),
              default=None, help="With --point: the rays network to play (default: a network "
                                 "fitted in about a second, benchmarks/steering_net.py).")
def bench_eval(frames: int, repeats: int | None, backend: str, point: bool,
               checkpoint: Path | None) -> None:
    """train's frames/s with the evaluator on against off, alternating (target: cost <= 10%);
    with --point, the CPU seconds of one evaluation point, old path against batched."""
    if point:
        from benchmarks.eval_cost import point_main

        try:
            point_main(checkpoint, repeats or 7)
        except ValueError as exc:  # a checkpoint that does not fit a rays game
            fail(str(exc))
        return
    if checkpoint is not None:
        fail("--checkpoint goes with --point")
    from benchmarks.eval_cost import main

    main(frames, repeats or 3, backend)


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
@click.option("--seed-from", type=click.IntRange(min=0), default=0, show_default=True,
              help="The first seed (so that two commands can share one --out).")
def bench_stability(seeds: int, frames: int, backend: str, out: Path | None,
                    sets: tuple[str, ...], train: bool, seed_from: int) -> None:
    """Train seeds of the quick profile and summarise their evaluation curves (does learning
    hold?)."""
    from benchmarks.stability import main

    out = out or Path("runs") / f"stability-{backend}-{frames}"
    try:
        main(out, seeds, frames, backend, sets, train, seed_from)
    except ValueError as exc:
        fail(str(exc))


@bench.command("snapshots")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Directory of bench stability runs kept with learner.checkpoint_period set "
                   "to the evaluation period.")
@click.option("--ensemble", "k", type=click.IntRange(min=1), default=4, show_default=True,
              help="Snapshots in the mean-Q ensemble.")
def bench_snapshots(out: Path, k: int) -> None:
    """Act with snapshots: a mean-Q ensemble of the last K, and the best point so far scored on
    held-out layouts, against the newest weights (after the fact, on kept runs)."""
    from benchmarks.snapshot_policies import main

    try:
        main(out, k)
    except (ValueError, FileNotFoundError) as exc:
        fail(str(exc))


@bench.command("gaps")
@click.argument("dirs", nargs=-1, required=True,
                type=click.Path(file_okay=False, exists=True, path_type=Path))
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="A PNG of the gaps' distributions, one line a directory.")
@click.option("--episodes", type=click.IntRange(min=1), default=None,
              help="Greedy episodes per run (default: the config's eval.episodes).")
def bench_gaps(dirs: tuple[Path, ...], out: Path | None, episodes: int | None) -> None:
    """The action gap along greedy paths of the final weights of bench stability runs (why a
    learner holds or swings)."""
    from benchmarks.action_gaps import main

    try:
        main(list(dirs), out, episodes)
    except (ValueError, FileNotFoundError) as exc:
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
@click.option("--backend", default=DEFAULT_BACKEND, show_default=True)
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
    from benchmarks.video_speed import benchmark

    result = benchmark(300, repeats)
    click.echo(f"300-step episode to MP4 ({result['frames']} frames): median "
               f"{result['render_encode_seconds']:.2f} s render + encode, "
               f"{result['render_seconds']:.2f} s render alone "
               f"({'meets' if result['render_encode_seconds'] <= 3 else 'MISSES'} target 3 s)")

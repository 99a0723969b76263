"""The command line's shared vocabulary: the options that several commands of ``launch.py`` (and
``launch.py bench``, ``benchmarks/cli.py``) declare alike, the group that turns a resource fault
into one line, and :func:`fail`, the one way a command ends in an error.

Choices and defaults come from the code that owns them, typed once: the tasks
(``game.world.TASKS``), the observation modes (``game.env.OBS_MODES``), the profiles
(``experiment.design.config.PROFILES``), the devices and their default (``learner.config``), the
default backend (``learner.backends.DEFAULT_BACKEND``). Each option keeps the name, help text and
default the user has always seen. The config options arrive in a command as one
:class:`experiment.runs.settings.ConfigChoice`, resolved by :func:`resolve`; what they say is
checked there, not here.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from experiment.design.config import PROFILES, RunConfig
from experiment.runs.settings import ConfigChoice, OptionConflict, resumed
from game.env import OBS_MODES
from game.world import TASKS
from learner.backends import DEFAULT_BACKEND
from learner.config import DEFAULT_DEVICE, DEVICES

if TYPE_CHECKING:  # a type only: the security module loads zmq
    from protocol.security import Security

TASK_NAMES = sorted(TASKS)


def fail(message: str) -> None:
    """End the command with ``error: MESSAGE`` on stderr, one line, and exit status 1."""
    from protocol.fields import PRINTABLE_LIMIT, printable
    from protocol.progress import end_lines

    end_lines()  # a live progress line first ends, so the message gets a line of its own
    # One line, whatever a peer put into it (control characters escaped, length capped).
    click.echo(f"error: {printable(message, 2 * PRINTABLE_LIMIT)}", err=True)
    sys.exit(1)


class Commands(click.Group):
    """The command group; a resource fault anywhere (a full disk, a read-only directory, too
    many open files) ends the command in one line saying what to free, not a traceback."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except OSError as exc:
            from protocol.checkpoint import disk_fault

            where = Path(exc.filename) if getattr(exc, "filename", None) else Path(".")
            fail(f"{ctx.invoked_subcommand or 'launch.py'}: {disk_fault(where, exc)}")


# ------------------------------------------------------------------------------- run config
# Each option's parameter, and the ConfigChoice field it fills.
_CHOICE_FIELDS = {"config_path": "config_path", "profile": "profile", "task": "task", "obs": "obs",
                  "seed": "seed", "frames": "frames", "games": "games",
                  "async_mode": "async_mode", "settings": "sets"}


def config_options(f: Callable[..., Any]) -> Callable[..., Any]:
    """The options that build a RunConfig, shared by train, learner and game; the command gets
    them as one ``choice`` (a ConfigChoice)."""
    options = [
        click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
                     help="A resolved config.json (as written into a run directory); other "
                          "config options then must not be given."),
        click.option("--profile", type=click.Choice(list(PROFILES)), default="quick",
                     show_default=True, help="Named preset: quick (rays, CPU minutes), pixels "
                                             "(quick's DQN on pixels with the paper's network, "
                                             "CPU hours) or paper (the paper's table; pixels, "
                                             "for a GPU)."),
        click.option("--task", type=click.Choice(TASK_NAMES), help="Task to train on."),
        click.option("--obs", type=click.Choice(OBS_MODES), help="Observation mode."),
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

    @functools.wraps(f)
    def command(**kwargs: Any) -> Any:
        choice = ConfigChoice(**{field: kwargs.pop(param) for param, field in
                                 _CHOICE_FIELDS.items()})
        return f(choice=choice, **kwargs)

    for option in reversed(options):
        command = option(command)
    return command


def resolve(choice: ConfigChoice, resume_dir: Path | None = None, run_dir: Path | None = None,
            backend: str | None = None) -> tuple[RunConfig, Path, str]:
    """:func:`experiment.runs.settings.resumed`, its refusals as click's usage errors (a conflict)
    and bad-parameter errors (a value)."""
    try:
        return resumed(choice, resume_dir, run_dir, backend)
    except OptionConflict as exc:
        raise click.UsageError(str(exc)) from None
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


run_dir_option = click.option("--run-dir", type=click.Path(file_okay=False, path_type=Path),
                              help="Run directory (default: runs/TASK-OBS-sSEED-TIME).")
device_option = click.option("--device", type=click.Choice(DEVICES), default=DEFAULT_DEVICE,
                             show_default=True, help="Where the learner trains.")
progress_option = click.option("--progress/--no-progress", default=True, show_default=True,
                               help="Show a live progress line on stderr.")


def _pin(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    if value:  # protocol/provenance.py: starts the command again, pinned, where it pins anything
        from protocol.provenance import restart_pinned

        restart_pinned()


portable_kernels_option = click.option(
    "--portable-kernels", is_flag=True, expose_value=False, callback=_pin,
    help="Pin one AVX2 kernel set (OPENBLAS_CORETYPE=Haswell, numpy's AVX-512 loops off) for "
         "this command and every process it starts, where the environment sets neither "
         "variable (a machine's own setting stands), so that a run's weights match across CPU "
         "families; recorded in machine.json. Not on Ray nodes.")
resume_option = click.option(
    "--resume", "resume_dir", type=click.Path(exists=True, file_okay=False, path_type=Path),
    help="Go on from the newest learner state in this run directory (its config.json is the "
         "config; no config options then).")


def check_backend(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """A backend name typo is a one-line usage error before anything is written."""
    from learner.backends import BACKENDS  # names only: imports no framework

    if value is not None and value not in BACKENDS:
        raise click.BadParameter(f"unknown backend {value!r}; known backends: "
                                 f"{', '.join(sorted(BACKENDS))}")
    return value


backend_option = click.option("--backend", default=None, callback=check_backend,
                              help=f"Learner backend (launch.py learner --list-backends; default "
                                   f"{DEFAULT_BACKEND}, or the resumed state's).")


# ------------------------------------------------------------------------------- security
key_path = click.Path(exists=True, dir_okay=False, path_type=Path)
insecure_option = click.option(
    "--insecure", is_flag=True,
    help="Allow a non-loopback address without CURVE keys (prints a warning): anyone who can "
         "reach the port can join the run and read its weights, unencrypted.")


NO_AUTH = "--no-authentication"
no_auth_option = click.option(
    "--no-authentication", "no_auth", is_flag=True,
    help="Go without the run's CURVE keys (prints a warning on every start): any local user can "
         "then join the run, take a game's place, send it transitions and read its weights. "
         "Without it a hand-started learner makes the run's keys in RUN_DIR/keys and admits only "
         "games holding them, and a game finds its key there.")


def warn_unauthenticated(who: str) -> None:
    """The warning of every start without keys (``--no-authentication`` or ``--insecure``)."""
    click.echo(f"warning: {who}: no CURVE keys ({NO_AUTH}): any local user can join this run, "
               "take a game's place, send transitions and read the weights", err=True)


def build_security(role: str, keys: Path | None, peer: tuple[Path, ...] | Path | None,
                   insecure: bool, peer_option: str) -> Security:
    """The Security of a learner (role "bind") or a game ("connect") from its options."""
    from protocol.security import ClientKeys, Security, ServerKeys

    if (keys is None) != (not peer):
        given, missing = ("--keys", peer_option) if keys is not None else (peer_option, "--keys")
        raise click.UsageError(f"{given} needs {missing} too")
    if keys is None:
        return Security(insecure=insecure)
    # --allow-keys is repeatable (a tuple), --server-key one file.
    return Security(ServerKeys(keys, tuple(peer)) if role == "bind"  # type: ignore[arg-type]
                    else ClientKeys(keys, peer), insecure=insecure)  # type: ignore[arg-type]


GAMES_CONFIG = "THE_GAMES_CONFIG"  # the learner's placeholder for the game's config, in a refusal


def game_refused(exc: Exception, config: RunConfig) -> str:
    """A game's failure message; for a learner that refused the game's config (its hint names
    ``config-diff RUN/config.json THE_GAMES_CONFIG``, a file the learner cannot know), the
    game's resolved config is written to a file of the temporary directory named by its hash,
    and the hint names that file, so that it can be run as it stands."""
    error = getattr(exc, "error", None)  # protocol.transport.RemoteError's Error message
    if error is None or getattr(error, "code", "") != "mismatch" or GAMES_CONFIG not in error.message:
        return f"game: {exc}"
    import shlex
    import tempfile

    from experiment.design.config import config_hash, save_config

    path = Path(tempfile.gettempdir()) / f"trl-game-config-{config_hash(config)}.json"
    save_config(config, path)
    return f"game: the learner refused this game: {error.message.replace(GAMES_CONFIG, shlex.quote(str(path)))}"

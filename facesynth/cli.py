"""The ``facesynth`` command line: a thin layer over each stage module's ``run(cfg)``.

Every subcommand takes ``--config FILE.yaml`` and repeatable ``--set section.key=value``;
the stage's ``io`` keys are options of their own (``io.manifest`` -> ``--manifest``). The
effective config is validated before any work and written to ``<out>/config.resolved.yaml``.

Exit codes: 0 the job finished (item failures are listed, not fatal); 2 bad configuration or
input; 3 a system error or too many failed items (rerun to resume); 130 interrupted (Ctrl-C),
143 stopped by SIGTERM (a scheduler's preemption or time limit).
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Any

import click

from . import __version__
from .config import Field, dump_config, load_config, schema_help
from .errors import ConfigError, FacesynthError, JobError, JobInterrupted
from .runner import RUN_SCHEMA

MODEL_LICENSE = ("The default 3D model is the Surrey Face Model (downloaded on first use), free for "
                 "non-commercial use only; see README.")

# (command, module, schema attribute, run attribute, where the runner works, one-line help).
# Where the runner works: "out" -- in io.out, and it writes config.resolved.yaml there once the
# folder accepted the run (a refused resume must leave the old one); "cache" -- in a folder of
# its own (the CLI writes the config); None -- no runner (the run options that apply are used,
# the others are noted).
COMMANDS = [
    ("bake", "facesynth.bake", "SCHEMA", "run", None,
     "Ray-cast generic 3D heads from fixed target poses into lookup tables (once, offline)."),
    ("landmarks", "facesynth.landmarks", "SCHEMA", "run", "out",
     "Detect faces, their 68 iBUG landmarks and head pose over a manifest (or import given ones)."),
    ("render", "facesynth.render", "SCHEMA", "run", "out",
     "Render every image of a manifest to new 3D views with the baked tables (a 2D warp)."),
    ("train-features", "facesynth.train_features", "SCHEMA", "run", "cache",
     "Extract face features and fit PCA + power normalization on a training split."),
    ("evaluate", "facesynth.evaluate", "SCHEMA", "run", "cache",
     "Verification (TAR@FAR, ROC) and identification (CMC) on LFW, IJB-A/CS2 or generic pairs."),
]
# run options a command without the runner has no use for (bake: one process, no items)
NO_RUNNER_IGNORES = ("workers", "num_shards", "shard_index", "shard_size", "retry_failed", "wait_locked",
                     "max_failure_rate")

RUN_OPTIONS = [  # (option, run key, click type, help)
    ("--workers", "workers", int, "processes working on items, this one included (default: all cores of this job)"),
    ("--num-shards", "num_shards", int, "split into N shards (default: SLURM array size, else by --shard-size)"),
    ("--shard-index", "shard_index", int, "run only shard I (default: SLURM_ARRAY_TASK_ID, else all)"),
    ("--shard-size", "shard_size", int, "items per shard (default 1000)"),
    ("--max-failure-rate", "max_failure_rate", float, "fail loudly above this fraction of failed items"),
]
RUN_FLAGS = [
    ("--overwrite", "overwrite", "redo finished shards instead of resuming"),
    ("--retry-failed", "retry_failed", "retry items that failed in an earlier run"),
    ("--wait-locked", "wait_locked", "wait for shards another process is working on (then skip them) instead "
     "of leaving them to it"),
    ("--quiet", "quiet", "no progress bar"),
    ("--log-json", "log_json", "structured JSON log lines on stderr"),
]


def _schema(module_name: str, attr: str) -> dict:
    mod = importlib.import_module(module_name)
    return {**RUN_SCHEMA, **getattr(mod, attr)}


def _click_type(f: Field) -> Any:
    t = f.type[0] if isinstance(f.type, tuple) else f.type
    if f.choices:
        return click.Choice([str(c) for c in f.choices])
    return {int: int, float: float, bool: bool}.get(t, str)


def _print_result(result: Any) -> None:
    if isinstance(result, dict):
        text = result.get("text")
        if text:
            click.echo(text)
        else:
            click.echo(json.dumps({k: v for k, v in result.items()}, indent=1, default=str))


def _make_command(name: str, module_name: str, schema_attr: str, run_attr: str, runner: str | None,
                  short: str) -> click.Command:
    try:
        schema = _schema(module_name, schema_attr)
    except ImportError as e:  # keep the rest of the CLI usable if one stage's deps are broken
        why = str(e)  # `e` itself is unbound once the except block ends

        @click.command(name, help=f"{short}\n\nUnavailable: {why}")
        def broken() -> None:
            raise click.ClickException(f"{name} is unavailable: {why}")
        return broken

    io_fields: dict[str, Field] = dict(schema.get("io", {}))

    def callback(config: str | None, overrides: tuple[str, ...], **opts: Any) -> None:
        extra: dict[str, dict] = {"io": {}, "run": {}}
        for key in io_fields:
            v = opts.pop(key, None)
            if v is not None:
                extra["io"][key] = v
        for _opt, key, _t, _h in RUN_OPTIONS:
            if opts.get(key) is not None:
                extra["run"][key] = opts[key]
        for _opt, key, _h in RUN_FLAGS:
            if opts.get(key):
                extra["run"][key] = True
        try:
            cfg = load_config(schema, config, overrides, extra)
            if runner is None:
                unused = [k for k in NO_RUNNER_IGNORES if cfg["run"].get(k) != schema["run"][k].default]
                if unused:
                    click.echo(f"facesynth {name}: {', '.join('run.' + k for k in unused)} has no effect here "
                               "(it works in one process, not over a manifest)", err=True)
            out = cfg.get("io", {}).get("out")
            if out and runner != "out":
                dump_config(cfg, Path(out) / "config.resolved.yaml")
            run = getattr(importlib.import_module(module_name), run_attr)
            quiet = bool(cfg["run"]["quiet"]) or (runner is None and bool(cfg["run"]["log_json"]))
            result = run(cfg, progress=not quiet)
        except ConfigError as e:
            click.echo(f"facesynth {name}: configuration error: {e}", err=True)
            sys.exit(2)
        except JobInterrupted as e:
            click.echo(f"facesynth {name}: {e}", err=True)
            sys.exit(128 + e.signum)
        except JobError as e:
            click.echo(f"facesynth {name}: {e}", err=True)
            sys.exit(3)
        except FacesynthError as e:
            click.echo(f"facesynth {name}: {e}", err=True)
            sys.exit(2)
        except OSError as e:
            click.echo(f"facesynth {name}: system error: {e}", err=True)
            sys.exit(3)
        _print_result(result)

    keys = "\n".join(f"  {line}" for line in schema_help({k: v for k, v in schema.items() if k != "io"}).splitlines())
    help_text = (f"{short}\n\n{MODEL_LICENSE if name in ('bake', 'render') else ''}\n\n"
                 f"Config keys (set in --config FILE.yaml or with --set section.key=value):\n\n\b\n{keys}")
    params: list[click.Parameter] = [
        click.Option(["--config", "config"], type=click.Path(dir_okay=False), default=None,
                     help="YAML config file (see configs/)."),
        click.Option(["--set", "overrides"], multiple=True, metavar="SECTION.KEY=VALUE",
                     help="override one config value (typed as YAML; repeatable)."),
    ]
    for key, f in io_fields.items():
        t = _click_type(f)
        if t is bool:
            params.append(click.Option([f"--{key.replace('_', '-')}", key], is_flag=True, default=None,
                                       help=f"{f.help} [io.{key}]"))
        else:
            params.append(click.Option([f"--{key.replace('_', '-')}", key], type=t, default=None,
                                       help=f"{f.help}{' (required)' if f.required else ''} [io.{key}]"))
    for opt, key, t, h in RUN_OPTIONS:
        note = " (no effect here)" if runner is None and key in NO_RUNNER_IGNORES else ""
        params.append(click.Option([opt, key], type=t, default=None, help=f"{h}{note} [run.{key}]"))
    for opt, key, h in RUN_FLAGS:
        note = " (no effect here)" if runner is None and key in NO_RUNNER_IGNORES else ""
        params.append(click.Option([opt, key], is_flag=True, default=False, help=f"{h}{note} [run.{key}]"))
    return click.Command(name, callback=callback, params=params, help=help_text, short_help=short,
                         context_settings={"max_content_width": 100})


class _Group(click.Group):
    """Lists commands in pipeline order, not alphabetically, and builds a stage's command (which
    imports the stage: trimesh, dlib, ...) only when it is asked for, so `facesynth landmarks`
    does not pay for importing the bake or evaluate wings."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return [spec[0] for spec in COMMANDS] + [c for c in self.commands if c not in _SPECS]

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name in _SPECS and name not in self.commands:
            self.add_command(_make_command(*_SPECS[name]))
        return super().get_command(ctx, name)


_SPECS = {spec[0]: spec for spec in COMMANDS}


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="facesynth")
def main() -> None:
    """facesynth: inflate face datasets with new 3D views of every face at the cost of a 2D
    image warp, and measure what that does to face recognition.

    Pipeline: bake (once) -> landmarks -> render -> train-features -> evaluate.
    Run `facesynth demo` for a first look on a built-in sample.
    """
    from .runner.worker import dump_stacks_on_signal

    dump_stacks_on_signal()  # kill -USR2 <pid>: a stuck job's stacks on stderr


@main.command("demo")
@click.option("--out", type=click.Path(file_okay=False), default="sample-out", show_default=True,
              help="folder for the sample inputs, tables, landmarks and renders")
@click.option("--workers", type=int, default=None, help="processes working on items, this one included (default: all cores)")
def demo(out: str, workers: int | None) -> None:
    """Run the whole render pipeline on a built-in sample face (from scikit-image's data).

    Bakes the default tables (downloads the Surrey Face Model on first use, or reads
    $FACESYNTH_MIRROR), detects landmarks, renders every view and writes a contact sheet.
    """
    from .demo import run_demo  # the whole pipeline's imports (trimesh, dlib): only when asked for

    try:
        result = run_demo(Path(out), workers=workers)
    except FacesynthError as e:
        click.echo(f"facesynth demo: {e}", err=True)
        sys.exit(2 if isinstance(e, ConfigError) else 3)
    click.echo(result["text"])


if __name__ == "__main__":
    main()

"""Stages cached by content: a rerun recomputes only what changed.

A stage is a function that writes into its own folder, ``OUT/stages/NAME``. Its key is the hash
of the part of the study configuration it reads, the keys of the stages it depends on and the
code version (a hash of the package's source and data files). A stage whose ``stage.json``
holds the current key is reused; otherwise it runs into a temporary folder that replaces the old
one only when it succeeded, so a failed or interrupted stage leaves every earlier result intact
and no temporary folder (one left by a killed run is removed by the next).
"""

from __future__ import annotations

import functools
import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from hevmpc import __version__
from hevmpc.errors import InputError
from hevmpc.experiments.config import StudyConfig
from hevmpc.outputs import TMP_INFIX, remove_stale, replace_dir, temporary_dir

RUN_MARKER = "run.json"
WORK_INFIX = ".work-"
"""``OUT/stages/.NAME.work-KEY``: a stage's resumable scratch (``StageContext.work_dir``)."""
_CODE_SUFFIXES = (".py", ".toml", ".csv", ".json", ".xml", ".c", ".h")


@functools.cache
def code_version() -> str:
    """Hash of every source and data file of the installed package."""
    digest = hashlib.sha256()
    root = Path(str(resources.files("hevmpc")))
    for path in sorted(root.rglob("*")):
        if path.suffix in _CODE_SUFFIXES and "__pycache__" not in path.parts:
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


@dataclass
class StageContext:
    """What a stage sees: its config, its output folder, its inputs' folders, a reporter."""

    config: StudyConfig
    out_dir: Path
    inputs: dict[str, Path]
    quiet: bool = False
    log: Callable[[str], None] = print
    work_dir: Path | None = None
    """Scratch that survives an interrupted run of this stage with this key (a resumable stage,
    e.g. the NMPC data collection, keeps its finished parts here); removed once the stage is done."""
    workers: int | None = None
    """Local worker processes of the stages that run jobs (None: the study file's ``[collect]
    workers``). Where the work runs is not part of any key: the results are the same."""
    scheduler: str | None = None
    """Address of a Dask scheduler that runs those stages' jobs instead (``hevmpc.jobs``)."""


@dataclass(frozen=True)
class Stage:
    """One stage of the pipeline: its name, the stages it reads, its part of the config, its function."""

    name: str
    depends: tuple[str, ...]
    settings: Callable[[StudyConfig], Any]
    """The part of the configuration the stage reads (anything JSON-serialisable)."""
    run: Callable[[StageContext], dict[str, Any]]
    """Writes into ``ctx.out_dir``; returns a small JSON summary kept in ``stage.json``."""
    description: str = ""


@dataclass
class StageOutcome:
    """How a stage went: its key, whether it was reused, its run time in s (0 if reused), its summary."""

    name: str
    key: str
    cached: bool
    seconds: float
    summary: dict[str, Any] = field(default_factory=dict)


def stage_key(stage: Stage, config: StudyConfig, upstream: dict[str, str]) -> str:
    """The stage's cache key: a hash of its settings, its inputs' keys and the code version."""
    payload = {
        "stage": stage.name,
        "settings": stage.settings(config),
        "inputs": {name: upstream[name] for name in stage.depends},
        "code": code_version(),
    }
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def prepare_run_dir(out: Path) -> None:
    """A run folder is reused (its stages are keyed); any other existing folder is refused."""
    foreign = out.exists() and not (out / RUN_MARKER).exists()
    if foreign and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out}: exists and is not a hevmpc run folder (choose another --out)")
    (out / "stages").mkdir(parents=True, exist_ok=True)
    (out / RUN_MARKER).write_text(json.dumps({"hevmpc": __version__}) + "\n")


def run_stages(
    stages: list[Stage],
    config: StudyConfig,
    out: Path,
    *,
    quiet: bool = False,
    log: Callable[[str], None] = print,
    workers: int | None = None,
    scheduler: str | None = None,
) -> list[StageOutcome]:
    """Run the stages in order into ``OUT/stages``, reusing each whose key is unchanged; their
    outcomes. ``workers`` and ``scheduler`` say where the stages' jobs run (``StageContext``)."""
    prepare_run_dir(out)
    keys: dict[str, str] = {}
    outcomes = []
    for i, stage in enumerate(stages, start=1):
        key = stage_key(stage, config, keys)
        keys[stage.name] = key
        final = out / "stages" / stage.name
        marker = final / "stage.json"
        if marker.exists() and json.loads(marker.read_text()).get("key") == key:
            summary = json.loads(marker.read_text()).get("summary", {})
            outcomes.append(StageOutcome(stage.name, key, True, 0.0, summary))
            if not quiet:
                log(f"[{i}/{len(stages)}] {stage.name}: up to date")
            continue
        if not quiet:
            log(f"[{i}/{len(stages)}] {stage.name}: {stage.description or 'running'} ...")
        prefix = f".{stage.name}{TMP_INFIX}"
        remove_stale(out / "stages", prefix)
        tmp = temporary_dir(out / "stages", prefix)
        work = out / "stages" / f".{stage.name}{WORK_INFIX}{key}"
        for stale in (out / "stages").glob(f".{stage.name}{WORK_INFIX}*"):
            if stale != work:  # scratch of another configuration: never resumed
                shutil.rmtree(stale, ignore_errors=True)
        t0 = time.perf_counter()
        try:
            ctx = StageContext(
                config=config,
                out_dir=tmp,
                inputs={name: out / "stages" / name for name in stage.depends},
                quiet=quiet,
                log=log,
                work_dir=work,
                workers=workers,
                scheduler=scheduler,
            )
            summary = stage.run(ctx)
            seconds = time.perf_counter() - t0
            record = {"key": key, "stage": stage.name, "seconds": seconds, "summary": summary}
            (tmp / "stage.json").write_text(json.dumps(record, indent=2, default=str) + "\n")
            replace_dir(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        shutil.rmtree(work, ignore_errors=True)
        outcomes.append(StageOutcome(stage.name, key, False, seconds, summary))
        if not quiet:
            log(f"[{i}/{len(stages)}] {stage.name}: done in {seconds:.1f} s")
    return outcomes


def publish_report(out: Path, stage_index: Path) -> Path:
    """Copy the report stage's folder to ``OUT/report`` (replaced whole); its index.html."""
    target = out / "report"
    prefix = f".report{TMP_INFIX}"
    remove_stale(out, prefix)
    tmp = temporary_dir(out, prefix)
    try:
        shutil.copytree(stage_index.parent, tmp / "report")
        replace_dir(tmp / "report", target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target / stage_index.name

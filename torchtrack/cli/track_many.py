"""``torchtrack track-many``: track a batch of recordings, one task per recording (local or on Ray).

LIST is a text file with one recording per line: ``SEQUENCE [ACTOR DB]`` (whitespace-separated;
``#`` starts a comment; relative paths are relative to the list file's folder). A line without
ACTOR and DB uses ``--actor`` and ``--db``. Each recording is tracked exactly as ``torchtrack
track SEQUENCE --actor ACTOR --db DB --out DIR/NAME`` would (the same function, called in the
task), NAME being the sequence's file or folder name (``_2``, ``_3``, ... for repeats).

The tasks exchange paths only; each runs on one torch thread (``--threads``). A recording that
fails (unreadable, nobody in view, a killed worker) is reported with its path and the others
complete; the exit code is then 1. Re-running skips the recordings finished before with the same
inputs and options (``--force`` tracks them again); a recording whose run was cut off continues
from its last complete chunk (``track --resume``). ``DIR/track_many.json`` lists every recording,
its output folder and how it ended.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import shlex
from dataclasses import dataclass
from pathlib import Path

from ..errors import TorchtrackError
from . import UsageError

log = logging.getLogger(__name__)

TASK_FUNCTION = "torchtrack.cli.track_many:track_task"
#: ``track`` options passed through to every recording: (flag, takes a value)
PASS_THROUGH = (("--tracker", True), ("--camera", True), ("--mesh-every", True), ("--overlay-frames", True),
                ("--video", False), ("--start", True), ("--stop", True), ("--threads", True),
                ("--strict", False), ("--chunk", True))


@dataclass(frozen=True)
class Recording:
    """One line of the list: the sequence, its actor and database (None: the defaults), the line number."""

    sequence: str
    actor: str | None
    db: str | None
    line: int


def add_parser(sub) -> None:
    from ..scale.executor import add_executor_options
    from .track import KINDS

    p = sub.add_parser(
        "track-many", help="track a batch of recordings (one task each; --executor ray for several at once)",
        description="Track every recording of LIST as `torchtrack track` does, into DIR/<name>/; failures are "
                    "reported with their recording while the others complete; finished recordings are skipped "
                    "on a re-run.",
        epilog="LIST: one recording per line, `SEQUENCE [ACTOR DB]`, # comments, paths relative to the list file.\n"
               "example: torchtrack track-many recordings.txt --actor me.actor.npz --db me.posedb.npz --out out/batch\n"
               "         torchtrack track-many lab.txt --out /shared/tracks --executor ray --ray-address auto",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("list", metavar="LIST", help="text file: one recording per line, `SEQUENCE [ACTOR DB]`")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (one sub-folder per recording)")
    p.add_argument("--actor", help="actor for lines that name none (.actor.npz, M1..F2 or 'mean')")
    p.add_argument("--db", help="pose database for lines that name none")
    p.add_argument("--tracker", choices=KINDS, default=None, help="tracker kind (default personalised)")
    p.add_argument("--camera", help="camera.json for every recording (default: the one beside each input)")
    p.add_argument("--mesh-every", type=int, default=None, metavar="N", help="write the mesh every N frames")
    p.add_argument("--overlay-frames", type=int, default=None, metavar="K", help="frames in each overlay strip")
    p.add_argument("--video", action="store_true", help="also write overlay.mp4 per recording")
    p.add_argument("--start", type=int, default=None, help="first frame of every recording")
    p.add_argument("--stop", type=int, default=None, help="frame to stop before")
    p.add_argument("--threads", type=int, default=None, help="torch threads per recording (default 1)")
    p.add_argument("--strict", action="store_true", help="a bad input frame fails its recording")
    p.add_argument("--chunk", type=int, default=None, metavar="N", help="results written every N frames")
    p.add_argument("--force", action="store_true", help="track again the recordings finished by an earlier run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor_options(p)
    p.set_defaults(func=run)


# ------------------------------------------------------------------------ the list
def read_list(path: str | Path) -> list[Recording]:
    """The recordings of a list file (paths made absolute against its folder)."""
    path = Path(path)
    if not path.is_file():
        raise TorchtrackError(f"{path}: recording list not found" + (" (it is a folder)" if path.is_dir() else ""))
    base, out = path.resolve().parent, []
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        try:
            words = shlex.split(raw, comments=True)
        except ValueError as exc:
            raise TorchtrackError(f"{path}:{n}: cannot read the line ({exc})") from None
        if not words:
            continue
        if len(words) not in (1, 3):
            raise TorchtrackError(f"{path}:{n}: expected `SEQUENCE` or `SEQUENCE ACTOR DB`, got {len(words)} fields")
        seq = str(base / words[0])
        actor = None if len(words) == 1 else _spec(base, words[1])
        db = None if len(words) == 1 else str(base / words[2])
        out.append(Recording(seq, actor, db, n))
    if not out:
        raise TorchtrackError(f"{path}: the list names no recording")
    return out


def _spec(base: Path, actor: str) -> str:
    """An actor spec from the list: a benchmark name or 'mean' as it is, else a path."""
    return actor if "/" not in actor and not actor.endswith(".npz") else str(base / actor)


def output_names(recordings: list[Recording]) -> list[str]:
    """A folder name per recording: the sequence's name (stack suffix removed); where names repeat,
    the parent folder's name joined in front ("walk_sequence"), then _2, _3 for what still repeats."""
    def stem(r: Recording, parts: int) -> str:
        p = Path(r.sequence)
        name = p.name.removesuffix(".npz").removesuffix(".npy")
        return "_".join([*(q.name for q in list(p.parents)[:parts - 1][::-1] if q.name), name])

    first = [stem(r, 1) for r in recordings]
    names = [s if first.count(s) == 1 else stem(r, 2) for s, r in zip(first, recordings)]
    out, seen = [], {}
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}_{seen[n]}")
    return out


def _options(args) -> list[str]:
    opts = []
    for flag, valued in PASS_THROUGH:
        v = getattr(args, flag[2:].replace("-", "_"))
        if valued and v is not None:
            opts += [flag, str(v)]
        elif not valued and v:
            opts.append(flag)
    return opts


def _parse_track(argv: list[str]):
    """``track`` arguments through the track command's own parser (errors as TorchtrackError)."""
    from . import track as cli

    parser = argparse.ArgumentParser(prog="torchtrack", exit_on_error=False)
    cli.add_parser(parser.add_subparsers())
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return parser.parse_args(["track", *argv])
    except (argparse.ArgumentError, SystemExit) as exc:
        raise UsageError(f"track {' '.join(argv)}: {err.getvalue().strip() or exc}") from None


def track_tasks(recordings: list[Recording], out: str | Path, args):
    """One task per recording; checks that every line has an actor and a database."""
    from ..scale.executor import Task

    out, opts, tasks = Path(out), _options(args), []
    for r, name in zip(recordings, output_names(recordings)):
        actor, db = r.actor or args.actor, r.db or args.db
        if db is None:
            raise UsageError(f"line {r.line} ({r.sequence}) names no database and --db is not given")
        folder = (out / name).resolve()
        argv = [r.sequence, "--db", db, "--out", str(folder), *(["--actor", actor] if actor else []), *opts]
        _parse_track(argv)  # bad options fail here, once, before any task runs
        record = folder / "track_many.task.json"
        if args.force:
            record.unlink(missing_ok=True)
        inputs = [p for p in (r.sequence, actor, db, args.camera) if p and Path(p).exists()]
        tasks.append(Task(f"track_{name}", TASK_FUNCTION, {"argv": argv, "out": str(folder)}, str(record),
                          f"recording {r.sequence} (list line {r.line})", inputs=tuple(inputs),
                          threads=args.threads or 1))
    return tasks


# ------------------------------------------------------------------------ the task
def track_task(argv: list[str], out: str, progress: bool = False) -> dict:
    """Track one recording: ``torchtrack track ARGV`` in this process (continuing a cut-off run in
    ``out``); returns the summary's numbers and the output files."""
    from . import track as cli

    argv = [*argv, "--no-progress"]
    resume = (Path(out) / "run.json").is_file() and not (Path(out) / "summary.json").is_file()
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        code = None
        if resume:
            try:
                code = cli.run(_parse_track([*argv, "--resume"]))
            except UsageError as exc:  # other settings or nothing to resume: start over
                log.info("%s: not resuming (%s)", out, exc)
        if code is None:
            code = cli.run(_parse_track(argv))
    if code == 130:  # Ctrl-C inside track (which wrote what it had): stop the batch, not just this task
        raise KeyboardInterrupt
    if code != 0:
        raise TorchtrackError(f"track exited with code {code}: {text.getvalue().strip()}")
    s = json.loads((Path(out) / "summary.json").read_text())
    return {"out": out, "message": text.getvalue().strip(), "status": s["status"], "frames": s["frames"],
            "tracked_frames": s["tracked_frames"], "lost_frames": s["lost_frames"], "fps": s["fps"],
            "resumed_at_position": s.get("resumed_at_position"),
            "outputs": [str(Path(out) / "tracking.npz"), str(Path(out) / "summary.json")]}


# ------------------------------------------------------------------------ the driver
def run(args) -> int:
    from ..scale.executor import OptionsError, executor_from_args, run_tasks, write_run_report

    recordings = read_list(args.list)
    tasks = track_tasks(recordings, args.out, args)
    try:
        executor = executor_from_args(args, progress=False)
    except OptionsError as exc:
        raise UsageError(str(exc)) from None
    try:
        report = run_tasks(executor, tasks, progress=not args.no_progress, desc="recordings")
    finally:
        executor.close()
    rows = []
    for r, t, o in zip(recordings, tasks, report.outcomes):
        res = o.result or {}
        rows.append({"sequence": r.sequence, "line": r.line, "out": t.params["out"], "status": o.status,
                     "error": o.error, **{k: res.get(k) for k in ("frames", "tracked_frames", "lost_frames", "fps")}})
        what = f"{res['tracked_frames']}/{res['frames']} frames tracked" if o.ok else o.error
        print(f"{o.status:8s} {r.sequence} -> {t.params['out']}: {what}")
    write_run_report(Path(args.out) / "track_many.json", report, {"list": str(Path(args.list).resolve()),
                                                                   "recordings": rows})
    print(report.summary())
    if report.failed:
        raise TorchtrackError(f"{len(report.failed)} of {len(tasks)} recordings failed (listed above; details in "
                              f"{Path(args.out) / 'track_many.json'})")
    return 0

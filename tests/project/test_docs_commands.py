"""Every ``pbts`` command that README.md and docs/ show runs, in a short form.

Each documented command is taken from the fenced code blocks (continuation lines joined, comments
dropped), and from the README's prose where a code span holds a whole command, and run through ``pbts_drake.apps.cli.main`` in the order the page gives, so that one page's
collect, train and servo chain as a reader would run them. They run in a temporary folder laid
out as a clone (the repository's ``models``, ``sdf`` and ``pbts_drake`` linked in), so that a
page's relative paths hold and its outputs, defaults included, land there. The short form caps
steps, samples, trials and epochs, writes every output under that folder, stands in loopback emulators
and a video for the real robot and camera, writes the page's YAML blocks to the ``my.yaml`` it
names, and copies a shipped object to the ``my_part.sdf`` it names. A command the short form
cannot run (an elided ``...``, a running Ray cluster) is listed in :data:`NOT_RUNNABLE`, which
must stay short and exact.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import pytest
from test_readme import _CODE_SPAN, DOCS, README, REPO, fenced_blocks

PAGES = [README, *DOCS, REPO / "sdf" / "objects" / "README.md"]

#: Commands shown as a pattern, not to run as they stand (exact text, page).
NOT_RUNNABLE = {
    ("pbts collect ... --ray auto --workers 16", "docs/scaling.md"),  # a running Ray cluster
    ("pbts collect ... --randomise my_levels.yaml", "docs/scaling.md"),  # elided options
}

#: What an emulator prints once it serves (its signal handlers in place).
READY_LINE = "press Ctrl-C to stop"
#: The short form's caps.
MAX_STEPS = 12
MAX_SAMPLES = 40
VIDEO_FRAMES = 12
MAX_CAMERA_SAMPLES = VIDEO_FRAMES - 2  # a frame a sample, from the camera's video
MAX_TRIALS = 1
MAX_WORKERS = 2
SHEAR_STUDY_SIZES = {"--n-train": "24", "--n-val": "8", "--n-test": "8"}
SPLIT_SIZES = {"--n-train": "24", "--n-val": "8"}  # of the short form's samples
#: What the temporary folder links of the repository, as a clone has them.
CLONE_LINKS = ("models", "sdf", "pbts_drake")
#: Options whose value is written: it goes to the workspace wherever the page puts it.
OUTPUT_OPTIONS = ("--out", "--report", "--export-best", "--html", "--diagram")


def documented_commands(text: str) -> list[str]:
    """The ``pbts ...`` command lines of a page's fenced blocks, continuations joined, comments dropped."""
    commands = []
    for block in fenced_blocks(text):
        line = ""
        for raw in block:
            line += raw.rstrip()
            if line.endswith("\\"):
                line = line[:-1] + " "
                continue
            if line.lstrip().startswith("pbts "):
                commands.append(shlex.join(shlex.split(line, comments=True)))
            line = ""
    return commands


def inline_commands(text: str) -> list[str]:
    """The code spans of a page's prose that hold a whole ``pbts`` command (one the parser takes,
    with options, no placeholder): e.g. the README's ``pbts servo --control velocity --speed 20``."""
    from pbts_drake.apps.cli import build_parser

    body, inside = [], False
    for line in text.splitlines():
        if line.lstrip().startswith(("```", "~~~")):
            inside = not inside
        elif not inside:
            body.append(line)
    commands = []
    for match in _CODE_SPAN.finditer("\n".join(body)):
        words = shlex.split(match.group(0).strip("`"))
        if words[:1] != ["pbts"] or not any(w.startswith("--") for w in words) or "..." in words:
            continue
        if any(re.fullmatch(r"[A-Z_]{2,}", w) for w in words):
            continue  # a placeholder (DIR, FILE)
        if "--help" in words:
            continue
        try:
            with contextlib.redirect_stderr(io.StringIO()):
                build_parser().parse_args(words[1:])
        except SystemExit:  # an option named in passing, not a command
            continue
        commands.append(shlex.join(words))
    return commands


def page_commands(page: Path) -> list[str]:
    """What the test runs of ``page``: its command blocks, then (the README) its whole inline commands."""
    text = page.read_text()
    return documented_commands(text) + (inline_commands(text) if page == README else [])


def yaml_blocks(text: str) -> list[str]:
    """The page's ```yaml blocks."""
    blocks, current = [], None
    for line in text.splitlines():
        if current is None and line.strip().startswith("```yaml"):
            current = []
        elif current is not None and line.strip().startswith("```"):
            blocks.append("\n".join(current))
            current = None
        elif current is not None:
            current.append(line)
    return blocks


@dataclass
class Stand_ins:
    """What the short form puts where a page names a real rig or the reader's own files."""

    workspace: Path
    rapid: Callable[[], str]  # rapid://HOST:PORT of a running emulator
    camera: Callable[[], Path]  # a video of simulated TacTip frames
    egm_port: Callable[[], int]  # a free UDP port for the EGM driver


def _value(words: list[str], option: str) -> Optional[str]:
    for i, word in enumerate(words):
        if word == option and i + 1 < len(words):
            return words[i + 1]
        if word.startswith(option + "="):
            return word.split("=", 1)[1]
    return None


def _set(words: list[str], option: str, value: str) -> None:
    for i, word in enumerate(words):
        if word == option and i + 1 < len(words):
            words[i + 1] = value
            return
        if word.startswith(option + "="):
            words[i] = f"{option}={value}"
            return
    words += [option, value]


def _cap(words: list[str], option: str, cap: int) -> None:
    value = _value(words, option)
    if value is not None and int(value) > cap:
        _set(words, option, str(cap))


def short_form(command: str, stand_ins: Stand_ins) -> list[str]:
    """``command``'s arguments (without ``pbts``) as the test runs them."""
    workspace = stand_ins.workspace
    words = shlex.split(command)[1:]
    sub = words[0]
    out = []
    for word in words:  # the reader's files, and where the page writes
        if word.startswith("runs/"):
            word = str(workspace / word)
        elif word.startswith("--start=runs/"):
            word = f"--start={workspace / word.split('=', 1)[1]}"
        if word.startswith("rapid://"):
            word = stand_ins.rapid()
        elif word.startswith("postgresql://") or word == "$PBTS_STORAGE":
            word = f"sqlite:///{workspace / 'search.db'}"
        elif word in ("my_part.sdf", "my.yaml", "my_levels.yaml"):
            word = str(workspace / word)
        out.append(word)
    words = out
    for option in OUTPUT_OPTIONS:  # e.g. --report docs/results.md: not into the repository's own files
        value = _value(words, option)
        if value is not None and not Path(value).is_relative_to(workspace):
            _set(words, option, str(workspace / "written" / value))
    if _value(words, "--camera") is not None:
        _set(words, "--camera", str(stand_ins.camera()))
    robot = _value(words, "--robot")
    if robot is not None and robot.startswith("egm://"):
        _set(words, "--robot", f"egm://127.0.0.1:{stand_ins.egm_port()}")
    if sub in ("servo", "replay"):
        velocity_path = _value(words, "--control") == "velocity" and _value(words, "--steps") is None
        if not velocity_path:  # under velocity control the steps follow from the speed: run them all
            _set(words, "--steps", _value(words, "--steps") or str(MAX_STEPS))
            _cap(words, "--steps", MAX_STEPS)
    if sub in ("collect", "evaluate"):
        _cap(words, "--samples", MAX_CAMERA_SAMPLES if _value(words, "--camera") else MAX_SAMPLES)
    if sub in ("train", "search"):
        _set(words, "--epochs", "1")
        for option, value in SPLIT_SIZES.items():
            _cap(words, option, int(value))
    if sub == "search":
        _cap(words, "--trials", MAX_TRIALS)
        if _value(words, "--export-trial") is not None:  # the page's trial of its own search: the short one's first
            _set(words, "--export-trial", "0")
    if sub in ("search", "collect"):
        _cap(words, "--workers", MAX_WORKERS)
    if sub == "shear-study":
        for option, value in SHEAR_STUDY_SIZES.items():
            _set(words, option, value)
        _set(words, "--time-limit", "1")
    if sub == "experiment" and "--list" not in words:
        words.append("--quick")
    if sub == "bench":
        _set(words, "--repeats", "1")
        _set(words, "--out", str(workspace / "bench.json"))
    if "--overwrite" not in words and sub not in ("collect", "search", "egm-emulator") and _writes_over(words):
        words.append("--overwrite")  # the page runs two commands into one folder
    return words


def _writes_over(words: list[str]) -> bool:
    out = _value(words, "--out")
    return out is not None and Path(out).exists() and any(Path(out).iterdir())


def _needed_datasets(words: list[str]) -> list[Path]:
    """Datasets a command reads that the page collects elsewhere (the test collects them first)."""
    return [Path(v) for v in (_value(words, "--data"), _value(words, "--with-data")) if v and not Path(v).exists()]


def _loop_of_a_short_trained_model(words: list[str], code: int, short_trained: set[Path]) -> bool:
    """A servo run on a model that the short form trained may lose the object (exit 1): such a
    network has seen a few samples once. It must still have run, and recorded, to its end."""
    model = _value(words, "--model")
    if words[0] != "servo" or code != 1 or model is None or Path(model) not in short_trained:
        return False
    summary = json.loads((Path(_value(words, "--out")) / "summary.json").read_text())
    return summary["status"] == "failed" and summary["steps_recorded"] >= 1


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Emulators:
    """The loopback peers a page's real-rig commands talk to, started when first needed."""

    def __init__(self, workspace: Path):
        self.workspace = workspace
        self._rapid = None
        self._video = None
        self._egm: Optional[subprocess.Popen] = None
        self._egm_port: Optional[int] = None

    def rapid(self) -> str:
        from pbts_drake.abb.rapid_emulator import RapidEmulator
        from pbts_drake.station.make_station import Irb120ModelOf

        if self._rapid is None:
            self._rapid = RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf()).start()
        host, port = self._rapid.address
        return f"rapid://{host}:{port}"

    def camera(self) -> Path:
        if self._video is None:
            self._video = _edge_video(self.workspace / "camera.avi")
        return self._video

    def egm_port(self) -> int:
        if self._egm_port is None:
            self._egm_port = _free_udp_port()
        return self._egm_port

    def start_egm(self, words: list[str]) -> None:
        """Runs a page's ``pbts egm-emulator`` command, sending to the driver's stand-in port, until
        its ready line."""
        _set(words, "--sensor", f"127.0.0.1:{self.egm_port()}")
        self.stop_egm()
        log = self.workspace / "egm_emulator.log"
        with open(log, "w") as output:
            self._egm = subprocess.Popen([sys.executable, "-m", "pbts_drake.apps.cli", *words], cwd=REPO,
                                         stdout=output, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 300  # only against a hang: the ready line ends the wait
        while READY_LINE not in log.read_text():
            if self._egm.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"the EGM emulator is not serving (exit {self._egm.poll()}): {log.read_text()}")
            time.sleep(0.05)

    def stop_egm(self) -> None:
        if self._egm is not None:
            self._egm.send_signal(signal.SIGTERM)
            try:
                self._egm.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                self._egm.kill()
                self._egm.communicate()
            self._egm = None

    def close(self) -> None:
        self.stop_egm()
        if self._rapid is not None:
            self._rapid.stop()


def _edge_video(path: Path) -> Path:
    """A few raw TacTip frames on the disk's edge, as a camera would give them, written as a video."""
    import cv2
    import numpy as np

    from pbts_drake.core.pose import to_transform
    from pbts_drake.station.config import ObjectSpec
    from pbts_drake.station.tactip_rig import TactipRig

    rig = TactipRig([ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])])
    frames = [rig.press(to_transform([55.0, 0.0, 10.0, 0, 0, 0])).camera_image]
    for depth in np.linspace(-1.5, -4.5, VIDEO_FRAMES - 1):
        frames.append(rig.slide(to_transform([55.0, -2.0, depth, 0, 0, 0]),
                                to_transform([55.0, 0.0, depth, 0, 0, 0])).camera_image)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (640, 480), False)
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


def _prepare_readers_files(page_text: str, workspace: Path) -> None:
    """The reader's own object (a copy of the shipped disk) and the page's YAML blocks as my.yaml."""
    from pbts_drake.core.paths import sdf_dir

    part = workspace / "my_part.sdf"
    shutil.copy(sdf_dir() / "objects" / "disk.sdf", part)
    blocks = yaml_blocks(page_text)
    if blocks:
        text = "\n".join(re.sub(r"/path/to/\w+\.sdf", str(part), block) for block in blocks)
        (workspace / "my.yaml").write_text(text)
    (workspace / "my_levels.yaml").write_text("{pins: [331], noise: [0, 6]}\n")


def run_page(page: Path, workspace: Path, monkeypatch) -> list[str]:
    """Runs every documented command of ``page`` in its short form; returns what failed."""
    from pbts_drake.apps.cli import main

    text = page.read_text()
    workspace.mkdir(parents=True, exist_ok=True)
    for name in CLONE_LINKS:
        (workspace / name).symlink_to(REPO / name)
    _prepare_readers_files(text, workspace)
    emulators = _Emulators(workspace)
    stand_ins = Stand_ins(workspace, emulators.rapid, emulators.camera, emulators.egm_port)
    where = str(page.relative_to(REPO))
    failures = []
    short_trained: set[Path] = set()  # models the short form trained (on a few samples, for an epoch)
    monkeypatch.chdir(workspace)  # a clone's paths, and the commands' default outputs, are there
    monkeypatch.setattr("sys.stdin", open(os.devnull))  # --meshcat waits for Enter: none comes
    try:
        for command in page_commands(page):
            if (command, where) in NOT_RUNNABLE:
                continue
            words = short_form(command, stand_ins)
            if words[0] == "egm-emulator":
                emulators.start_egm(words)
                continue
            for dataset in _needed_datasets(words):
                feature = "edge" if "edge" in dataset.name else "surface"
                assert main(["collect", "--feature", feature, "--samples", str(MAX_SAMPLES), "--seed", "7",
                             "--out", str(dataset)]) == 0
            code = main(words)
            if words[0] == "train" and code == 0:
                short_trained.add(Path(_value(words, "--out")))
            if code != 0 and not _loop_of_a_short_trained_model(words, code, short_trained):
                failures.append(f"{where}: `{command}` exited {code} (run as: pbts {shlex.join(words)})")
    finally:
        emulators.close()
    return failures


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_documented_commands_run(page, tmp_path, monkeypatch):
    failures = run_page(page, tmp_path, monkeypatch)
    assert not failures, "\n".join(failures)


def test_the_pages_show_commands():
    """The extraction finds the commands (so that a change of format cannot empty this test)."""
    counts = {str(p.relative_to(REPO)): len(page_commands(p)) for p in PAGES}
    assert sum(counts.values()) >= 45, counts
    assert "pbts servo --control velocity --speed 20" in page_commands(README)
    for page in ("README.md", "docs/posenet.md", "docs/hardware.md", "docs/scaling.md", "docs/architecture.md"):
        assert counts[page] >= 3, counts


def test_every_not_runnable_command_is_on_its_page():
    for command, page in NOT_RUNNABLE:
        assert command in documented_commands((REPO / page).read_text()), (command, page)


def test_a_broken_command_fails(tmp_path, monkeypatch):
    """A page with a command that fails makes the test fail, naming it."""
    page = tmp_path / "docs" / "broken.md"
    page.parent.mkdir()
    page.write_text("Try:\n\n```\npbts servo --feature edge --steps 2 --out runs/ok\n"
                    "pbts servo --start 1,2,3 --out runs/broken   # six numbers needed\n```\n")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    failures = run_page(page, tmp_path / "workspace", monkeypatch)
    assert len(failures) == 1 and "--start 1,2,3" in failures[0], failures


def test_short_form():
    stand_ins = Stand_ins(Path("/w"), lambda: "rapid://127.0.0.1:1234", lambda: Path("/w/camera.avi"), lambda: 4321)
    words = short_form("pbts servo --robot rapid://192.168.125.1:5000 --camera 0 --steps 100 --out runs/rig", stand_ins)
    assert words == ["servo", "--robot", "rapid://127.0.0.1:1234", "--camera", "/w/camera.avi", "--steps",
                     str(MAX_STEPS), "--out", "/w/runs/rig"]
    words = short_form("pbts servo --robot egm://127.0.0.1:6510 --control velocity --speed 20", stand_ins)
    assert "--steps" not in words and "egm://127.0.0.1:4321" in words
    assert short_form("pbts collect --feature edge --samples 10000 --out runs/d", stand_ins)[4] == str(MAX_SAMPLES)
    assert short_form("pbts experiment all --report docs/results.md", stand_ins) == [
        "experiment", "all", "--report", "/w/written/docs/results.md", "--quick"]

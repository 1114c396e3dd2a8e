"""Services stay on loopback, motions and waits are bounded, messages name the culprit (issue 19)."""

from __future__ import annotations

import argparse
import importlib.util
import ipaddress
import os
import time
from pathlib import Path

import pytest

from pbts_drake.apps.cli import _meshcat, main
from pbts_drake.apps.collect import Collect, CollectionStation
from pbts_drake.core.outputs import OpenNew, OutputExistsError, PrepareRunFolder, WriteAtomically
from pbts_drake.station.make_station import MakeMeshcat


def _listening_addresses(pids=("self",), udp=False) -> dict[str, str]:
    """The local addresses of the listening TCP (or bound UDP) sockets of processes ``pids``, by
    socket inode (from /proc)."""
    inodes = set()
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:  # gone, or not ours to read
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    addresses = {}
    for table in ("/proc/net/udp", "/proc/net/udp6") if udp else ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != ("07" if udp else "0A") or fields[9] not in inodes:  # 07: UDP unconnected; 0A: LISTEN
                continue
            raw = bytes.fromhex(fields[1].split(":")[0])
            # /proc prints each 32-bit word in host (little-endian) order
            words = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
            address = ipaddress.ip_address(words)
            addresses[fields[9]] = str(getattr(address, "ipv4_mapped", None) or address)  # ::ffff:a.b.c.d as a.b.c.d
    return addresses


def _descendants() -> list[int]:
    """The pids of this process's children, theirs, and so on (from /proc)."""
    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            parents.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry))
    found, todo = [], [os.getpid()]
    while todo:
        children = parents.get(todo.pop(), [])
        found += children
        todo += children
    return found


def _opened_by(make) -> tuple[object, list[str]]:
    """Calls ``make()``; returns what it made and the addresses of the listening sockets it opened."""
    before = _listening_addresses()
    made = make()
    return made, [a for inode, a in _listening_addresses().items() if inode not in before]


def test_meshcat_listens_on_loopback_only_by_default():
    meshcat, opened = _opened_by(MakeMeshcat)
    assert opened and all(ipaddress.ip_address(a).is_loopback for a in opened), opened


@pytest.mark.slow
def test_a_local_ray_cluster_listens_on_loopback_only(tmp_path, monkeypatch):
    """While ``--ray local`` collects, every listening socket of Ray's processes (GCS, raylet,
    agents, the actors) is on loopback."""
    if importlib.util.find_spec("ray") is None:  # (not imported: --ray local keeps Ray on loopback before it is)
        pytest.skip("Ray is not installed (pip install 'pbts-drake[ray]')")
    from pbts_drake.apps import collect

    seen = {}
    write = collect._write

    def listing_once_running(results, *args):
        def first_then_rest():
            iterator = iter(results)
            yield next(iterator)  # Ray is up and an actor has taken a sample
            seen.update(_listening_addresses(["self", *_descendants()]))
            yield from iterator
        return write(first_then_rest(), *args)

    monkeypatch.setattr(collect, "_write", listing_once_running)
    Collect("edge", 2, seed=11, out_dir=tmp_path / "data", progress=False, workers=1, ray="local")
    assert len(seen) >= 3, seen  # the GCS server, the raylet, a worker at least
    assert all(ipaddress.ip_address(a).is_loopback for a in seen.values()), seen
    assert len((tmp_path / "data" / "labels.csv").read_text().splitlines()) == 3


def test_the_egm_driver_binds_loopback_only_by_default(tmp_path):
    from pydrake.systems.analysis import Simulator
    from test_egm_driver import EmulatorProcess, egm_scenario, free_udp_port

    from pbts_drake.servo.builder import BuildServoDiagram
    from pbts_drake.station.make_station import StationDriver

    port = free_udp_port()
    with EmulatorProcess(port, tmp_path) as emulator:
        servo = BuildServoDiagram(egm_scenario(port, 3))
        driver = StationDriver(servo.station)
        before = _listening_addresses(udp=True)
        try:
            Simulator(servo.diagram).Initialize()
            opened = [a for inode, a in _listening_addresses(udp=True).items() if inode not in before]
        finally:
            driver.Close()
        emulator.stop()
    assert opened and all(ipaddress.ip_address(a).is_loopback for a in opened), opened


def test_the_command_line_meshcat_is_loopback_unless_asked(caplog):
    meshcat, opened = _opened_by(lambda: _meshcat(argparse.Namespace(meshcat_host=None)))
    assert opened and all(ipaddress.ip_address(a).is_loopback for a in opened), opened
    open_meshcat, opened = _opened_by(lambda: _meshcat(argparse.Namespace(meshcat_host="*")))
    assert opened and not any(ipaddress.ip_address(a).is_loopback for a in opened), opened
    assert "anyone who can reach it" in caplog.text


def test_a_far_slide_is_refused_before_it_renders(tmp_path, capsys, monkeypatch):
    from pbts_drake.station.tactip_rig import TactipRig

    frames = []
    render_frame = TactipRig.frame
    monkeypatch.setattr(TactipRig, "frame", lambda self, X_BS: frames.append(X_BS) or render_frame(self, X_BS))
    code = main(["render", "--pose", "0,0,-2,0,0,0", "--slide-from", "1000000,0,-2,0,0,0", "--out", str(tmp_path)])
    assert code == 2
    assert "longer than the limit of 100 mm" in capsys.readouterr().err
    assert frames == [] and not (tmp_path / "raw.png").exists()  # refused before the first frame


def test_a_far_collection_move_is_refused_before_it_starts(tmp_path):
    station = CollectionStation("surface")
    station.objects[0].pose = [375.0, 0.0, -1.0e6, 0.0, 0.0, 0.0]  # a kilometre below the base
    data = tmp_path / "data"
    with pytest.raises(ValueError, match="longer than the limit of 1000 mm"):
        Collect("surface", 2, 0, data, station=station, progress=False)
    # Refused before the first sample: no image, no labelled row.
    assert not (data / "images").exists() or not any((data / "images").iterdir())
    if (data / "labels.csv").exists():
        assert len((data / "labels.csv").read_text().splitlines()) <= 1


def test_replay_of_a_missing_log_names_the_file(tmp_path, capsys):
    missing = tmp_path / "nowhere.lcm"
    assert main(["replay", "--log", str(missing), "--out", str(tmp_path / "replay")]) == 2
    assert str(missing) in capsys.readouterr().err


def test_outputs_refuse_links_and_earlier_files(tmp_path):
    target = tmp_path / "target.txt"
    target.write_text("keep")
    link = tmp_path / "out.csv"
    link.symlink_to(target)
    with pytest.raises(OutputExistsError):
        OpenNew(link)
    WriteAtomically(link, "new")
    assert target.read_text() == "keep" and link.read_text() == "new" and not link.is_symlink()
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "summary.json").write_text("{}")
    with pytest.raises(OutputExistsError, match="--overwrite"):
        PrepareRunFolder(folder, ["trajectory.csv", "summary.json"])
    assert (folder / "summary.json").read_text() == "{}"
    PrepareRunFolder(folder, ["trajectory.csv", "summary.json"], overwrite=True)
    assert not (folder / "summary.json").exists()
    with pytest.raises(ValueError, match="is a file"):
        PrepareRunFolder(target, ["x"])


def test_a_pose_that_starts_with_a_minus_sign_is_read_as_a_pose(tmp_path):
    from pbts_drake.apps.cli import _attach_pose_values

    argv = ["servo", "--reference", "-1,0,-3,0,0,0", "--steps", "2", "--out", str(tmp_path / "run")]
    assert _attach_pose_values(argv)[1] == "--reference=-1,0,-3,0,0,0"
    assert main(argv) == 0
    assert '"reference": [\n    -1.0' in (tmp_path / "run" / "summary.json").read_text()


def test_an_lcm_url_drake_cannot_open_is_refused_before_the_run(tmp_path, capsys):
    assert main(["servo", "--lcm", "bogus://x", "--steps", "2", "--out", str(tmp_path / "run")]) == 2
    assert "bogus://x" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_training_into_a_folder_with_a_model_is_refused_before_it_starts(tmp_path, capsys):
    import shutil

    from pbts_drake.core.paths import models_dir

    model = tmp_path / "model"
    shutil.copytree(models_dir() / "surface", model)
    before = {p.name: p.read_bytes() for p in model.iterdir()}
    assert main(["train", "--data", str(tmp_path / "no_data_needed"), "--out", str(model), "--epochs", "1"]) == 2
    assert "give --overwrite" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in model.iterdir()} == before


def test_a_nan_reply_mid_run_ends_the_servo_run_by_name_and_keeps_its_steps(tmp_path, capsys):
    import json
    import threading

    from pbts_drake.abb.rapid_emulator import RapidEmulator
    from pbts_drake.abb.rapid_protocol import Command
    from pbts_drake.station.make_station import Irb120ModelOf

    def moves(server) -> int:
        return [int.from_bytes(r[:2], "big") for r in list(server.wire_log)].count(Command.MOVE_LINEAR)

    out = tmp_path / "run"
    with RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf()) as server:
        host, port = server.address

        def inject_after_five_moves():
            deadline = time.monotonic() + 60
            while moves(server) < 5 and time.monotonic() < deadline:
                time.sleep(0.002)
            server.inject("nan_joints", joint=3)

        injector = threading.Thread(target=inject_after_five_moves, daemon=True)
        injector.start()
        code = main(["servo", "--robot", f"rapid://{host}:{port}", "--steps", "200", "--out", str(out)])
        injector.join()
        codes = [int.from_bytes(r[:2], "big") for r in list(server.wire_log)]
    assert code == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and "joint_3" in summary["error"] and "nan" in summary["error"]
    assert summary["station"]["arm_status"]["faulted"]
    rows = (out / "trajectory.csv").read_text().splitlines()[1:]
    assert len(rows) == summary["steps_recorded"] >= 4
    last_joint_read = len(codes) - 1 - codes[::-1].index(Command.GET_JOINT_ANGLES)
    assert codes[last_joint_read + 1:] == [Command.CLOSE]  # nothing but the close after the bad reply


def test_a_collection_does_not_write_through_links_planted_in_its_folder(tmp_path):
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me")
    out = tmp_path / "data"
    (out / "images").mkdir(parents=True)
    (out / "images" / "000000.png").symlink_to(victim)  # an image's place: the link is replaced, not followed
    Collect("surface", 2, 0, out, progress=False)
    assert victim.read_text() == "keep me"
    image = out / "images" / "000000.png"
    assert image.is_file() and not image.is_symlink()
    assert len((out / "labels.csv").read_text().splitlines()) == 3
    for name, target in (("labels.csv", victim), ("images", tmp_path)):  # refused before anything is written
        planted = tmp_path / f"planted_{name}"
        planted.mkdir()
        (planted / name).symlink_to(target)
        with pytest.raises(ValueError, match=f"{planted}.*(labels.csv but no meta.json|is a symbolic link)"):
            Collect("surface", 2, 0, planted, progress=False)
        assert sorted(p.name for p in planted.iterdir()) == [name]
    assert victim.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == [
        "data", "planted_images", "planted_labels.csv", "precious.txt"]

"""Batch runs: sequence lists, the Dask engine, bad scans, failed sequences, the lock, SIGKILL."""

from __future__ import annotations

import ast
import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from click.testing import CliRunner
from kittishape.cli.main import cli

from kittishape.errors import UserError
from kittishape.run.batch import BatchOptions, parse_seqs, run_batch
from kittishape.run.config import PipelineConfig
from kittishape.tracking.frames import CropConfig
from tests.helpers import make_sequence

REPO = Path(__file__).resolve().parents[1]


def run(*args, ok: bool = True):
    res = CliRunner().invoke(cli, [str(a) for a in args])
    if ok:
        assert res.exit_code == 0, res.output
    return res


def tree(folder: Path, skip: tuple[str, ...] = ("run.json",)) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path → bytes), without the timing files."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name not in skip}


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory) -> Path:
    """Two tiny simulated sequences (ray-cast scans, simulated tracker output, true shapes)."""
    from kittishape.sim.sequence import simulate_sequence

    root = tmp_path_factory.mktemp("sim")
    simulate_sequence(root, 1, n_frames=3, n_cars=2, seed=0)
    simulate_sequence(root, 2, n_frames=2, n_cars=2, seed=1)
    return root


@pytest.fixture(scope="module")
def dask_cluster():
    """Two worker processes on the loopback interface; closed after the module."""
    pytest.importorskip("distributed")
    import warnings

    from dask.distributed import LocalCluster

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None,
                               silence_logs=logging.ERROR)
    yield cluster
    cluster.close()


# ------------------------------------------------------------------------------ --seq parsing
@pytest.mark.parametrize(("spec", "want"), [
    ("12", [12]), ("0-3", [0, 1, 2, 3]), ("1,4,12", [1, 4, 12]), ("4,1,1", [1, 4]),
    ("1,4-6", [1, 4, 5, 6]), (" 7 ", [7]), ("all", [3, 5]), ("ALL", [3, 5]), ("0017", [17]),
])
def test_seq_specs(spec, want):
    assert parse_seqs(spec, lambda: [5, 3]) == want


@pytest.mark.parametrize("spec", ["", "a", "1-", "-3", "5-2", "1,,2", "1.5", "12345", "1-2-3"])
def test_bad_seq_specs_are_user_errors(spec):
    with pytest.raises(UserError, match="--seq"):
        parse_seqs(spec, lambda: [])


def test_seq_all_finds_sequences_with_scans(tiny_calib, tmp_path):
    root = tmp_path / "k"
    for s in (2, 11):
        make_sequence(root, s, 2, tiny_calib, cars=1)
    (root / "training" / "velodyne" / "0005").mkdir()  # no scans: not a sequence
    (root / "training" / "velodyne" / "notes").mkdir()
    res = run("complete", "--seq", "all", "--root", root, "--tracks", "gt", "--method", "raw",
              "--out", tmp_path / "o")
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["0002", "0011", "summary.csv"]
    summary = pd.read_csv(tmp_path / "o" / "summary.csv", dtype={"seq": str})
    assert list(summary.seq) == ["0002", "0011"] and (summary.status == "done").all()
    assert "2 of 2 sequence(s) written, 0 failed" in res.stdout


def test_seq_all_without_root_is_the_embedded_default(tiny_calib, tmp_path, monkeypatch):
    import kittishape.sim.embedded as embedded

    root = make_sequence(tmp_path / "cache", 17, 2, tiny_calib, cars=1)
    asked = []
    monkeypatch.setattr(embedded, "embedded_root", lambda seq, quiet=False: asked.append(seq)
                        or root)
    monkeypatch.delenv("KITTISHAPE_ROOT", raising=False)
    run("complete", "--seq", "all", "--tracks", "gt", "--method", "raw", "--out", tmp_path / "o",
        "-q")
    assert asked == [17] and (tmp_path / "o" / "0017" / "frames.csv").is_file()


def test_missing_sequences_are_a_usage_error(tiny_root, tmp_path):
    res = run("complete", "--seq", "2-4", "--root", tiny_root, "--tracks", "gt", "--out",
              tmp_path / "o", ok=False)
    assert res.exit_code == 2 and "sequence 0002, 0004 not found" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------ distributed
@pytest.mark.slow
def test_two_workers_equal_the_serial_run(sim_root, small_weights, dask_cluster, tmp_path,
                                          monkeypatch):
    """`--workers 2` (a LocalCluster of 2 processes on 127.0.0.1) and `--scheduler` give the
    serial run's files byte for byte, a sequence cut into groups included; each worker loads
    the network once."""
    import dask.distributed

    args = ["complete", "--seq", "1-2", "--root", sim_root, "--weights", small_weights,
            "--group-frames", 3, "-q"]
    run(*args, "--out", tmp_path / "serial")
    serial = tree(tmp_path / "serial")
    assert len(serial) > 20 and len(list((tmp_path / "serial" / "0001").glob("*/track.json"))) > 1

    made = {}

    class Borrowed:  # the fixture's cluster stands in for the one --workers starts
        def __init__(self, **kw):
            made.update(kw)
            self.scheduler_address = dask_cluster.scheduler_address

        def close(self):
            made["closed"] = True

    monkeypatch.setattr(dask.distributed, "LocalCluster", Borrowed)
    run(*args, "--out", tmp_path / "workers", "--workers", 2)
    assert made == {"n_workers": 2, "threads_per_worker": 1, "processes": True,
                    "host": "127.0.0.1", "dashboard_address": None,
                    "silence_logs": logging.ERROR, "closed": True}
    assert tree(tmp_path / "workers") == serial

    cfg = PipelineConfig(seq=1, root=str(sim_root), out=str(tmp_path / "sched"),
                         weights=str(small_weights), crop=CropConfig())
    result = run_batch(cfg, [1, 2], BatchOptions(scheduler=dask_cluster.scheduler_address,
                                                 quiet=True, group_frames=3))
    assert not result.failed and result.engine.startswith("dask")
    assert result.method_loads and set(result.method_loads.values()) == {1}
    assert os.getpid() not in result.method_loads  # the work ran in the workers
    assert tree(tmp_path / "sched") == serial


def _loaded_by_complete(root: Path, out: Path, method: str, packages: tuple[str, ...]
                        ) -> list[str]:
    """The modules of ``packages`` that ``complete -q`` of ``method`` loaded, in a fresh
    interpreter."""
    code = ("import sys; from click.testing import CliRunner; from kittishape.cli.main import cli; "
            f"r = CliRunner().invoke(cli, ['complete', '--seq', '3', '--root', {str(root)!r}, "
            f"'--tracks', 'gt', '--method', {method!r}, '--out', {str(out)!r}, '-q']); "
            "assert r.exit_code == 0, r.output; "
            f"print(sorted(m for m in sys.modules if m.split('.')[0] in {packages!r}))")
    got = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert got.returncode == 0, got.stderr
    return ast.literal_eval(got.stdout.strip())


def test_serial_run_does_not_import_dask(tiny_root, tmp_path):
    assert _loaded_by_complete(tiny_root, tmp_path / "o", "raw", ("dask", "distributed")) == []


def test_quiet_light_run_imports_neither_pandas_nor_torch(tiny_root, tmp_path):
    """``complete -q`` of a light method writes its tables without pandas and needs no torch
    (each import ~0.2 s and more, against a whole run of ~2 s on the dense sequence)."""
    out = tmp_path / "o"
    assert _loaded_by_complete(tiny_root, out, "accumulate", ("pandas", "torch")) == []
    summary = (out / "summary.csv").read_text().splitlines()
    assert summary[0].startswith("seq,status,tracklets,frames,ok")
    assert summary[1].startswith("0003,done,2,")


def test_unreachable_scheduler_is_one_line(tiny_root, tmp_path):
    pytest.importorskip("distributed")
    import dask

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        res = run("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--method", "raw",
                  "--out", tmp_path / "o", "--scheduler", "tcp://127.0.0.1:9", ok=False)
    assert res.exit_code == 2 and "cannot reach the Dask scheduler" in res.output
    assert len(res.output.strip().splitlines()) == 1


# ------------------------------------------------------------------------------ bad data
def _corrupt(root: Path, seq: int, frame: int, how: str = "size") -> Path:
    p = root / "training" / "velodyne" / f"{seq:04d}" / f"{frame:06d}.bin"
    data = p.read_bytes()
    p.write_bytes(data[:-7] if how == "size" else b"\xff" * len(data))  # 0xff.. = NaN floats
    return p


def test_corrupt_scan_mid_sequence_is_recorded(tiny_calib, tmp_path):
    root = make_sequence(tmp_path / "k", 4, 6, tiny_calib, cars=2)
    _corrupt(root, 4, 2)
    _corrupt(root, 4, 4, how="nan")
    out = tmp_path / "o"
    res = run("complete", "--seq", 4, "--root", root, "--tracks", "gt", "--method", "accumulate",
              "--out", out)
    warnings = [ln for ln in res.stderr.splitlines() if "bad scan" in ln]
    assert len(warnings) == 2 and "frame 2" in warnings[0] and "multiple of 16" in warnings[0]
    frames = pd.read_csv(out / "0004" / "frames.csv")
    bad = frames[frames.status == "bad_scan"]
    assert sorted(set(bad.frame)) == [2, 4] and len(bad) == 4
    assert bad[bad.frame == 2].reason.str.contains("not a multiple of 16").all()
    assert bad[bad.frame == 4].reason.str.contains("non-finite").all()
    assert (frames[~frames.frame.isin([2, 4])].status == "ok").all()
    assert (frames.status == "ok").sum() == 8
    summary = pd.read_csv(out / "summary.csv")
    assert summary.bad_scan.tolist() == [4] and summary.bad_scans.tolist() == [2]
    assert summary.status.tolist() == ["done"] and "2 bad scan(s)" in res.stdout
    # the state is left untouched, as for a frame with no scan: frame 3 is the same output
    (root / "training" / "velodyne" / "0004" / "000002.bin").unlink()
    (root / "training" / "velodyne" / "0004" / "000004.bin").unlink()
    run("complete", "--seq", 4, "--root", root, "--tracks", "gt", "--method", "accumulate",
        "--out", tmp_path / "ref", "-q")
    for f in ("0010/000003.ply", "0011/000005.ply"):
        assert (out / "0004" / f).read_bytes() == (tmp_path / "ref" / "0004" / f).read_bytes()


def test_strict_fails_the_sequence_and_keeps_the_tables(tiny_calib, tmp_path):
    root = make_sequence(tmp_path / "k", 4, 4, tiny_calib, cars=2)
    _corrupt(root, 4, 2)
    out = tmp_path / "o"
    res = run("complete", "--seq", 4, "--root", root, "--tracks", "gt", "--method", "raw",
              "--out", out, "--strict", "-q", ok=False)
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert len(res.stderr.strip().splitlines()) == 1 and "--strict" in res.stderr
    # a failure mid-run still writes frames.csv for what finished, and run.json says so
    assert (out / "0004" / "frames.csv").is_file()
    run_json = json.loads((out / "0004" / "run.json").read_text())
    assert run_json["complete"] is False and "multiple of 16" in run_json["error"]
    assert pd.read_csv(out / "summary.csv").status.tolist() == ["failed"]


def test_failed_sequence_does_not_stop_the_others(tiny_calib, tmp_path):
    root = tmp_path / "k"
    for s in (1, 2, 3):
        make_sequence(root, s, 3, tiny_calib, cars=1)
    (root / "training" / "calib" / "0002.txt").write_text("R_rect 1 0 0\n")
    (root / "training" / "label_02" / "0003.txt").write_bytes(b"\xff\xfe garbage\n")
    res = run("complete", "--seq", "1-3", "--root", root, "--tracks", "gt", "--method", "raw",
              "--out", tmp_path / "o", ok=False)
    assert res.exit_code == 1 and "Traceback" not in res.output
    failures = [ln for ln in res.stderr.splitlines() if "failed" in ln]
    assert len(failures) == 2 and "0002" in failures[0] and "0003" in failures[1]
    assert "not a text" in failures[1]
    summary = pd.read_csv(tmp_path / "o" / "summary.csv", dtype={"seq": str})
    assert summary.status.tolist() == ["done", "failed", "failed"]
    assert summary.ok.tolist()[0] == 3 and "R_rect" in summary.error[1]
    assert "2 failed" in res.stdout


# ------------------------------------------------------------------------------ crash safety
def _kill_when(args: list[str], ready, cwd: Path) -> None:
    """Start `kittishape complete` in a subprocess and SIGKILL it as soon as ready() holds."""
    proc = subprocess.Popen([sys.executable, "-c", "from kittishape.cli.main import main; main()",
                             *args], cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not ready() and proc.poll() is None and time.monotonic() - t0 < 240:
            time.sleep(0.005)
        assert proc.poll() is None, "the run ended before it could be killed"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)


def test_sigkill_then_rerun_equals_an_uninterrupted_run(tiny_calib, tmp_path):
    """Killed once while writing the first tracklet's PLYs, then again (resumed) after a
    tracklet had finished; a third run ends with the uninterrupted run's files."""
    root = make_sequence(tmp_path / "k", 5, 14, tiny_calib, cars=3, stagger=4)
    args = ["complete", "--seq", "5", "--root", str(root), "--tracks", "gt", "--method",
            "accumulate", "-q"]
    run(*args, "--out", tmp_path / "ref")
    out = tmp_path / "o"
    seq_dir = out / "0005"
    _kill_when([*args, "--out", str(out)], lambda: any(seq_dir.glob("*/*.ply")), REPO)
    assert not any(seq_dir.glob("*/track.json"))
    assert (out / ".kittishape.lock").exists()  # the dead run's lock is left behind
    _kill_when([*args, "--out", str(out)], lambda: any(seq_dir.glob("*/track.json")), REPO)
    assert not (seq_dir / "frames.csv").exists()  # killed mid-run
    # what a killed writer leaves (its pid, thread and call in the name)
    (seq_dir / "0010" / ".000007.ply.4242-139872-3.tmp").write_bytes(b"half a file")
    run(*args, "--out", out)
    assert tree(out) == tree(tmp_path / "ref")
    assert not (out / ".kittishape.lock").exists()


def test_lock_refuses_a_concurrent_run_and_stale_locks_are_taken(tiny_root, tmp_path):
    out = tmp_path / "o"
    code = ("import sys, time; from kittishape.run.lock import RunLock; "
            f"l = RunLock({str(out)!r}); l.acquire(); print('locked', flush=True); "
            "time.sleep(120)")
    holder = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        args = ["complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--method",
                "raw", "--out", out]
        res = run(*args, ok=False)
        assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1
        assert f"in use by another kittishape run (pid {holder.pid}" in res.output
        assert not (out / "0003").exists()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=60)
    owner = json.loads((out / ".kittishape.lock").read_text())
    assert owner["pid"] == holder.pid  # stale: its process is gone
    res = run(*args)
    assert "took over the lock of a run that died" in res.stderr
    assert (out / "0003" / "frames.csv").is_file() and not (out / ".kittishape.lock").exists()

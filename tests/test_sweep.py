"""The adversarial sweep of issue 21, kept in the suite: one test per contract break it found
(``test_caseNN_*``, NN = the issue's number), driven through the CLI, and kill / interrupt trials
at a small size (SIGKILL, SIGTERM, SIGINT of a serial run once the first tracklet of a batch has
finished; a ``--workers 2`` run's whole process group). Every ``test_caseNN`` failed on main
before the fixes (case 9 in about half the runs: it races Dask's shutdown).

Every case is one of "nothing lost" (a symlinked lock, a user's folder, a full disk), "one line
and a clear exit status" (no traceback, no hang: the hang cases run in a subprocess with a
timeout, the Dask ones against a fake TCP server on 127.0.0.1) or "nothing silent" (nan options,
relative paths, settings that change outputs). Disk-full and read-only cases run in a private
mount namespace (``unshare -rm``) with a small tmpfs or a read-only bind mount, and skip where
the system allows none.

One file, over the usual length, on purpose: it is the issue's table, case by case, and the
cases share the spawning, snapshot and namespace helpers at its top, which no other module
needs.
"""

from __future__ import annotations

import json
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from tests.helpers import base, car_label, make_sequence, one_line

try:  # the layout of issue 18 installs the CLI as kittishape.cli
    from kittishape.cli.main import cli as CLI

    CLI_MODULE = "kittishape.cli.main"
except ImportError:
    from cli.main import cli as CLI

    CLI_MODULE = "cli.main"

REPO = Path(__file__).resolve().parents[1]
LONG = "n" * 300  # one path component over NAME_MAX (255 bytes)
NO_TRACEBACK = re.compile(r"Traceback|Error:|Exception", re.IGNORECASE)


# ------------------------------------------------------------------------------------ helpers
def run(*args, env: dict | None = None):
    """The CLI in this process (click's runner)."""
    return CliRunner().invoke(CLI, [str(a) for a in args], env=env)


def spawn_args(*args) -> list[str]:
    return [sys.executable, "-c", f"from {CLI_MODULE} import main; main()", *map(str, args)]


def spawn(*args, env: dict | None = None, timeout: float = 120, limit_gib: float | None = None,
          stdout=subprocess.PIPE) -> subprocess.CompletedProcess:
    """The CLI in a fresh interpreter, in its own process group, killed with its children after
    ``timeout`` s (a hang fails the test instead of the suite); ``limit_gib`` caps its address
    space, so that a run that would take the machine's memory fails fast instead."""
    def limit() -> None:
        if limit_gib:
            n = int(limit_gib * 2**30)
            resource.setrlimit(resource.RLIMIT_AS, (n, n))

    proc = subprocess.Popen(spawn_args(*args), cwd=REPO, stdout=stdout, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, **(env or {})},
                            start_new_session=True, preexec_fn=limit)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail(f"kittishape {' '.join(map(str, args))[:120]}: still running after "
                    f"{timeout:.0f} s")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def proc_line(p: subprocess.CompletedProcess, code: int) -> str:
    """``one_line`` (tests.helpers) for a subprocess."""
    assert p.returncode == code, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    return lines[0]


def tree(folder: Path, skip: tuple[str, ...] = ("run.json",)) -> dict[str, bytes]:
    """Every file under ``folder`` (relative path → bytes), without the timing files."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name not in skip}


def snapshot(folder: Path) -> dict[str, bytes | None]:
    """Every entry under ``folder``: files with their bytes, folders as None."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(folder.rglob("*"))}


@pytest.fixture
def finished(tiny_root, tmp_path) -> Path:
    """A finished raw run of the tiny sequence 0003 (``OUT``)."""
    out = tmp_path / "o"
    assert run(*base(tiny_root, out)).exit_code == 0
    return out


@pytest.fixture(scope="module")
def namespace(tmp_path_factory):
    """Runs a Python script as root of a private user and mount namespace, where it may mount
    a small tmpfs or a read-only bind mount; returns what the script printed (one JSON
    object). Skips where the system allows no such namespace."""
    probe = tmp_path_factory.mktemp("probe")
    got = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=64k none {probe}"
                          f" && mount -o remount,ro,size=64k {probe}"],
                         capture_output=True, text=True, timeout=30) if _have("unshare") else None
    if got is None or got.returncode != 0:
        pytest.skip("no private mount namespace here (unshare -rm, tmpfs): "
                    f"{got.stderr.strip() if got else 'no unshare'}")

    def in_ns(script: str, timeout: float = 240) -> dict:
        prelude = (f"import json, os, subprocess, sys\nCLI = {spawn_args()!r}\n"
                   f"REPO = {str(REPO)!r}\n"
                   "def sh(*a):\n    subprocess.run(a, check=True)\n"
                   "def cli(*a, **kw):\n    p = subprocess.run([*CLI, *map(str, a)], cwd=REPO, "
                   "capture_output=True, text=True, env={**os.environ, **kw})\n"
                   "    return {'rc': p.returncode, 'stderr': p.stderr}\n")
        p = subprocess.run(["unshare", "-rm", sys.executable, "-c", prelude + script],
                           capture_output=True, text=True, timeout=timeout)
        assert p.returncode == 0, p.stderr
        return json.loads(p.stdout.strip().splitlines()[-1])

    return in_ns


def _have(cmd: str) -> bool:
    from shutil import which

    return which(cmd) is not None


def _ns_line(r: dict, code: int) -> str:
    assert r["rc"] == code, r
    assert "Traceback" not in r["stderr"], r["stderr"]
    lines = r["stderr"].strip().splitlines()
    assert len(lines) == 1, r["stderr"]
    return lines[0]


class FakeServer:
    """A TCP server on 127.0.0.1 that is not a Dask scheduler: it accepts connections and
    either sends ``banner`` (a service speaking another protocol) or never says anything."""

    def __init__(self, banner: bytes | None) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.banner, self.conns = banner, []
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(c)
            if self.banner:
                try:
                    c.sendall(self.banner)
                except OSError:
                    pass

    def close(self) -> None:
        self.sock.close()
        for c in self.conns:
            c.close()


# ---------------------------------------------------------------------------- 1-2 data lost
def test_case01_lock_symlink_is_refused_and_its_target_kept(tiny_root, tmp_path):
    out, victim = tmp_path / "o", tmp_path / "victim.txt"
    victim.write_text("precious\n")
    out.mkdir()
    (out / ".kittishape.lock").symlink_to(victim)
    line = one_line(run(*base(tiny_root, out)), 2)
    assert "symbolic link" in line and ".kittishape.lock" in line
    assert victim.read_text() == "precious\n"
    assert not (out / "0003").exists()
    # an output that is a link is replaced, its target never written through
    (out / ".kittishape.lock").unlink()
    (out / "summary.csv").symlink_to(victim)
    assert run(*base(tiny_root, out)).exit_code == 0
    assert victim.read_text() == "precious\n" and not (out / "summary.csv").is_symlink()


def test_case02_temp_files_cleaned_only_when_ours(tiny_root, tmp_path, finished):
    # a user's folder where the run's folder would go: refused, and nothing in it touched
    mine = tmp_path / "mine"
    user = mine / "0003"
    (user / "sub").mkdir(parents=True)
    for name in ("notes.txt", ".draft.tmp", "sub/.x.tmp", ".frames.csv.12-34-5.tmp"):
        (user / name).write_text("the user's")
    before = snapshot(user)
    line = one_line(run(*base(tiny_root, mine)), 2)
    assert "not a kittishape run" in line
    assert snapshot(user) == before
    # in a run folder of ours: only the temporary files of our own writers go
    seq = finished / "0003"
    ours = [seq / "0007" / ".000001.ply.4242-139872-7.tmp", finished / ".summary.csv.1-2-3.tmp"]
    theirs = [seq / ".notes.tmp", seq / "0007" / ".scratch.tmp", seq / ".x.1-2.tmp"]
    for p in ours + theirs:
        p.write_text("half")
    assert run(*base(tiny_root, finished)).exit_code == 0
    assert not any(p.exists() for p in ours)
    assert all(p.read_text() == "half" for p in theirs)


# ------------------------------------------------------------------- 3-18 one line, no hang
def test_case03_disk_full_before_the_run_is_one_line(tiny_root, tmp_path, namespace):
    r = namespace(f"""
mnt = {str(tmp_path / 'disk')!r}
os.mkdir(mnt)
sh('mount', '-t', 'tmpfs', '-o', 'size=64k', 'none', mnt)
fd = os.open(os.path.join(mnt, 'filler'), os.O_WRONLY | os.O_CREAT)
try:
    while True:
        os.write(fd, b'x' * 4096)
except OSError:
    os.close(fd)
r = cli('complete', '--seq', 3, '--root', {str(tiny_root)!r}, '--tracks', 'gt', '--method',
        'raw', '--out', os.path.join(mnt, 'o'), '-q')
o = os.path.join(mnt, 'o')
r['left'] = sorted(os.listdir(o)) if os.path.exists(o) else None
print(json.dumps(r))
""")
    line = _ns_line(r, 2)
    assert "No space left on device" in line and ".kittishape.lock" in line
    assert r["left"] is None  # no empty lock file, no folder


@pytest.mark.parametrize("where", ["--out", "--root", "--tracks", "--weights", "consistency",
                                   "report", "report --out", "KITTISHAPE_CACHE",
                                   "simulate --out"])
def test_case04_name_too_long_is_one_line(tiny_root, tmp_path, finished, where):
    long = tmp_path / LONG
    env = None
    args = {
        "--out": base(tiny_root, long),
        "--root": ["complete", "--seq", 3, "--root", long, "-q"],
        "--tracks": ["complete", "--seq", 3, "--root", tiny_root, "--tracks", long, "--method",
                     "raw", "--out", tmp_path / "o2", "-q"],
        "--weights": ["complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--out",
                      tmp_path / "o2", "--weights", long, "-q"],
        "consistency": ["consistency", long],
        "report": ["report", long],
        "report --out": ["report", finished, "--track", 7, "--out", tmp_path / f"{LONG}.png"],
        "KITTISHAPE_CACHE": ["complete", "--seq", 17, "--method", "raw", "--out",
                             tmp_path / "o2", "-q"],
        "simulate --out": ["simulate", "--seq", 1, "--out", long, "-q"],
    }[where]
    if where == "KITTISHAPE_CACHE":
        env = {"KITTISHAPE_CACHE": str(long), "KITTISHAPE_ROOT": None}
    line = one_line(run(*args, env=env), 2)
    assert "File name too long" in line


def test_case05_cache_set_up_errors_are_one_line(tmp_path, namespace):
    no_root = {"KITTISHAPE_ROOT": None}
    args = ["complete", "--seq", 17, "--method", "raw", "--out", tmp_path / "o", "-q"]
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    line = one_line(run(*args, env={**no_root, "KITTISHAPE_CACHE": str(afile)}), 2)
    assert "afile" in line and "KITTISHAPE_CACHE" in line
    r = namespace(f"""
out = {{}}
for name in ('cache', 'home'):
    d = os.path.join({str(tmp_path)!r}, name)
    os.mkdir(d)
    sh('mount', '--bind', d, d)
    sh('mount', '-o', 'remount,bind,ro', d)
env = {{k: v for k, v in os.environ.items() if k not in ('KITTISHAPE_ROOT', 'KITTISHAPE_CACHE')}}
args = ('complete', '--seq', 17, '--method', 'raw', '--out', {str(tmp_path / 'o')!r}, '-q')
os.environ.clear(); os.environ.update(env)
out['cache'] = cli(*args, KITTISHAPE_CACHE=os.path.join({str(tmp_path)!r}, 'cache'))
out['home'] = cli(*args, HOME=os.path.join({str(tmp_path)!r}, 'home'))
print(json.dumps(out))
""")
    for k in ("cache", "home"):
        line = _ns_line(r[k], 2)
        assert "Read-only file system" in line and "--root" in line


def test_case06_scheduler_that_is_not_dask_is_one_line(tiny_root, tmp_path):
    server = FakeServer(b"SSH-2.0-OpenSSH_9.2p1 Debian-2\r\n" * 4)
    try:
        line = one_line(run(*base(tiny_root, tmp_path / "o", "--scheduler", server.address)), 2)
    finally:
        server.close()
    assert server.address in line and "not a Dask scheduler" in line
    assert not (tmp_path / "o").exists()


def test_case07_silent_or_closed_scheduler_times_out_in_seconds(tiny_root, tmp_path):
    server = FakeServer(None)  # accepts, never answers
    try:
        p = spawn(*base(tiny_root, tmp_path / "o", "--scheduler", server.address), timeout=40)
    finally:
        server.close()
    line = proc_line(p, 2)
    assert server.address in line and re.search(r"within \d+ s", line)
    # nothing listens on port 1: a connect timeout of a few seconds, named
    line = proc_line(spawn(*base(tiny_root, tmp_path / "o", "--scheduler", "tcp://127.0.0.1:1"),
                           timeout=60), 2)
    assert "tcp://127.0.0.1:1" in line and re.search(r"within \d+ s", line)
    assert not (tmp_path / "o").exists()


def test_case08_workers_are_capped_by_cores_and_memory(tiny_root, tmp_path):
    import psutil

    cores = len(os.sched_getaffinity(0))
    proc = subprocess.Popen(spawn_args(*base(tiny_root, tmp_path / "o", "--workers", 1000)),
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    most = 0
    try:
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 180:
            try:
                most = max(most, len(psutil.Process(proc.pid).children(recursive=True)))
            except psutil.Error:
                pass
            if most > cores + 4:  # a worker per core, and Dask's helpers
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
    assert most <= cores + 4, f"--workers 1000 started {most} processes on {cores} cores"
    assert proc.returncode == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and re.search(r"--workers 1000: using \d+ ", lines[0]), err
    used = int(re.search(r"using (\d+)", lines[0]).group(1))
    assert 1 <= used <= cores and "core" in lines[0] and "memory" in lines[0]
    assert (tmp_path / "o" / "0003" / "frames.csv").is_file()


@pytest.mark.slow
def test_case09_no_dask_noise_at_shutdown(tiny_root, tmp_path):
    """Workers' heartbeats racing the scheduler's shutdown logged CommClosedError tracebacks
    in about half the runs on main: two runs here."""
    for k in range(2):
        p = spawn("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--out",
                  tmp_path / f"o{k}", "--workers", 16, "-q", timeout=300)
        assert p.returncode == 0, p.stderr
        lines = p.stderr.strip().splitlines()
        # at most the line saying how many workers were used (on a machine of fewer cores)
        assert len(lines) <= 1 and not NO_TRACEBACK.search(p.stderr), p.stderr
        assert all(ln.startswith("kittishape: ") for ln in lines)


def test_case10_refused_run_leaves_nothing(tiny_root, tmp_path):
    out = tmp_path / "o"
    line = one_line(run(*base(tiny_root, out, "--scheduler", "foo")), 2)
    assert "--scheduler" in line and "foo" in line
    assert not out.exists()
    # the next run, with another method, is not refused as "a run with other settings"
    res = run("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--method",
              "accumulate", "--out", out, "-q")
    assert res.exit_code == 0, res.output


def test_case11_fifo_named_like_a_scan_is_a_bad_scan(tiny_root, tmp_path):
    scan = tiny_root / "training" / "velodyne" / "0003" / "000002.bin"
    scan.unlink()
    os.mkfifo(scan)
    p = spawn(*base(tiny_root, tmp_path / "o"), timeout=60)
    line = proc_line(p, 0)
    assert "frame 2: bad scan" in line and "not a regular file" in line
    frames = (tmp_path / "o" / "0003" / "frames.csv").read_text()
    assert frames.count(",bad_scan,") == 2


def test_case12_huge_sparse_scan_is_a_bad_scan(tiny_root, tmp_path):
    scan = tiny_root / "training" / "velodyne" / "0003" / "000001.bin"
    os.truncate(scan, 64 * 2**30)  # sparse: no disk used
    p = spawn(*base(tiny_root, tmp_path / "o"), timeout=120, limit_gib=4)
    line = proc_line(p, 0)
    assert "frame 1: bad scan" in line and str(64 * 2**30) in line


def test_case13_degenerate_box_is_a_status(tiny_root, tmp_path, small_weights):
    lab = tiny_root / "training" / "label_02" / "0003.txt"
    # a 1e-30 m box amid track 7's points
    lab.write_text(lab.read_text() + "".join(
        car_label(f, 9, 0.5 + 0.1 * f, 15.0 + 0.5 * f).replace("1.5 1.6 4.0", "1e-30 1e-30 1e-30")
        .replace(" 1.65 ", " 0.6 ") + "\n" for f in range(4)))
    out = tmp_path / "o"
    res = run("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--weights",
              small_weights, "--out", out, "--margin", 0.5, "--ground", 0, "-q")
    assert res.exit_code == 0, (res.output, res.exception)
    import pandas as pd

    frames = pd.read_csv(out / "0003" / "frames.csv")
    nine = frames[frames.track_id == 9]
    assert len(nine) == 4 and (nine.status == "bad_box").all()
    assert nine.reason.str.contains("degenerate").all()
    assert (frames[frames.track_id != 9].status == "ok").all()


@pytest.mark.parametrize("damage", ["identity_list", "root_dict", "deep"])
def test_case14_damaged_config_json(tiny_root, finished, damage):
    cfg_path = finished / "0003" / "config.json"
    cfg = json.loads(cfg_path.read_text())
    if damage == "identity_list":
        cfg["identity"] = [1, 2]
        cfg_path.write_text(json.dumps(cfg))
    elif damage == "root_dict":
        cfg["identity"]["root"] = {"a": 1}
        cfg_path.write_text(json.dumps(cfg))
    else:
        cfg_path.write_text("[" * 100_000 + "]" * 100_000)
    png = finished / "r.png"
    res = run("report", finished, "--track", 7, "--out", png)
    assert res.exit_code == 0, (res.output, res.exception)
    assert png.is_file() and "config.json" in res.stderr and "Traceback" not in res.output
    if damage == "deep":
        res = run("consistency", finished / "0003", "--no-save")
        assert res.exit_code == 0 and "0003" in res.stdout, (res.output, res.exception)
    line = one_line(run(*base(tiny_root, finished)), 2)
    assert "config.json" in line and "--overwrite" in line


def test_case15_duplicated_frames_rows_are_refused_by_report(finished):
    p = finished / "0003" / "frames.csv"
    head, *rows = p.read_text().splitlines(keepends=True)
    p.write_text(head + "".join(rows) + "".join(rows))
    for args in (["report", finished, "--out", finished / "r.png"], ["consistency", finished]):
        line = one_line(run(*args), 2)
        assert "frames.csv" in line


def test_case16_option_bounds_follow_from_the_machine(tiny_root, tmp_path):
    helptext = run("complete", "--help").output
    for opt in ("--points", "--batch-size"):
        block = helptext[helptext.index(opt):].split("\n  -")[0]
        assert re.search(r"<=x<=\d+", block), block
    line = one_line(run(*base(tiny_root, tmp_path / "o", "--points", 100_000_000_000)), 2)
    assert "--points" in line
    # a batch of 100000 rows would take some 10 MB each: refused before any work (the cap
    # on the address space makes a run that tried fail in seconds instead)
    p = spawn("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--out",
              tmp_path / "o", "--batch-size", 100_000, "-q", limit_gib=6, timeout=120)
    assert "--batch-size" in proc_line(p, 2)
    assert not (tmp_path / "o").exists()


def test_case17_stdout_on_a_full_device(finished, tiny_root, tmp_path):
    args = ["complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--method", "raw",
            "--out", tmp_path / "o2"]
    with open("/dev/full", "w") as full:
        for a in (args, ["consistency", finished]):
            line = proc_line(spawn(*a, stdout=full), 1)
            assert "standard output" in line and "No space left on device" in line
    assert (tmp_path / "o2" / "0003" / "frames.csv").is_file()  # the outputs were written


@pytest.mark.parametrize("header", [b"WIDTH\nHEIGHT 1\n", b"WIDTH 2\nHEIGHT\n"])
def test_case18_pcd_width_height_without_values(tmp_path, header):
    from kittishape.errors import UserError
    from kittishape.formats.ply import read_pcd

    p = tmp_path / "a.pcd"
    p.write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n" + header
                  + b"DATA ascii\n1 2 3\n4 5 6\n")
    with pytest.raises(UserError, match=r"WIDTH|HEIGHT"):
        read_pcd(p)


# ------------------------------------------------------------------ 19-27 silent or misleading
@pytest.mark.parametrize(("option", "value"), [("--margin", "nan"), ("--ground", "nan"),
                                               ("--min-score", "nan"), ("--margin", "inf")])
def test_case19_nan_options_refused(tiny_root, tmp_path, option, value):
    line = one_line(run(*base(tiny_root, tmp_path / "o", option, value)), 2)
    assert option in line and "finite" in line
    assert not (tmp_path / "o").exists()


def test_case20_resolved_paths_and_data_identity(tiny_calib, tmp_path, monkeypatch):
    out = tmp_path / "out"
    args = ["complete", "--seq", 3, "--root", "k", "--tracks", "k/training/tracker/data_0",
            "--method", "raw", "--out", out, "-q"]
    for d, seed in (("a", 0), ("b", 1)):  # the same relative paths, other data
        make_sequence(tmp_path / d / "k", 3, 3, tiny_calib, cars=1 + seed, score=5.0, seed=seed)
    monkeypatch.chdir(tmp_path / "a")
    assert run(*args).exit_code == 0
    ident = json.loads((out / "0003" / "config.json").read_text())["identity"]
    assert ident["root"] == str(tmp_path / "a" / "k")
    assert ident["tracks"] == str(tmp_path / "a" / "k" / "training" / "tracker" / "data_0")
    monkeypatch.chdir(tmp_path / "b")
    line = one_line(run(*args), 2)
    assert "other settings" in line and "root" in line
    # the same paths, the data changed in place: refused too
    monkeypatch.chdir(tmp_path / "a")
    trk = tmp_path / "a" / "k" / "training" / "tracker" / "data_0" / "0003.txt"
    trk.write_text(trk.read_text().replace(" 5.0\n", " 6.0\n"))
    line = one_line(run(*args), 2)
    assert "other settings" in line and "tracks" in line


def test_case21_group_frames_leave_outputs_alone(tiny_root, tmp_path):
    """Units of work of any size give the same files: a tracklet's batch row is the same in
    every unit (the shipped network's matrix products round differently by row)."""
    def complete(out, *extra):
        res = run("complete", "--seq", 3, "--root", tiny_root, "--tracks", "gt", "--out", out,
                  "-q", *extra)
        assert res.exit_code == 0, res.output
        return tree(out)

    whole = complete(tmp_path / "whole")
    assert len([k for k in whole if k.endswith(".ply")]) == 24
    assert complete(tmp_path / "groups", "--group-frames", 3) == whole


def test_case22_disk_full_mid_run_fails_the_sequence(tiny_root, tmp_path, namespace):
    ref = tmp_path / "ref"
    assert run(*base(tiny_root, ref)).exit_code == 0
    r = namespace(f"""
import shutil
mnt = {str(tmp_path / 'disk')!r}
os.mkdir(mnt)
sh('mount', '-t', 'tmpfs', '-o', 'size=200k', 'none', mnt)
args = ('complete', '--seq', 3, '--root', {str(tiny_root)!r}, '--tracks', 'gt', '--method',
        'raw', '--out', os.path.join(mnt, 'o'), '-q')
r = {{'full': cli(*args)}}
shutil.copytree(os.path.join(mnt, 'o'), {str(tmp_path / 'full')!r})
sh('mount', '-o', 'remount,size=16m', mnt)
r['freed'] = cli(*args)
shutil.copytree(os.path.join(mnt, 'o'), {str(tmp_path / 'after')!r})
print(json.dumps(r))
""")
    line = _ns_line(r["full"], 1)
    assert line.startswith("kittishape: sequence 0003 failed") and "No space left" in line
    full, want = tree(tmp_path / "full"), tree(ref)
    assert not [k for k in full if k.endswith(".tmp")]  # no half-written files
    for k, v in full.items():
        if k.endswith((".ply", "track.json")):
            assert v == want[k], k
    assert r["freed"]["rc"] == 0, r["freed"]
    assert tree(tmp_path / "after") == want


@pytest.mark.parametrize("args", [["complete", "--seq", 3, "--workers", 0],
                                  ["complete", "--seq", 3, "--frames", "5:5"],
                                  ["report", ".", "--frames", 0]])
def test_case23_option_errors_are_one_line(args):
    line = one_line(run(*args), 2)
    assert line.startswith("kittishape: error: ") and args[-2] in line


def test_case24_seq_all_without_the_first_sequence_s_tracks(tiny_calib, tmp_path):
    root = tmp_path / "k"
    for s in (0, 1):
        make_sequence(root, s, 3, tiny_calib, cars=1, score=5.0)
    (root / "training" / "tracker" / "data_0" / "0000.txt").unlink()
    res = run("complete", "--seq", "all", "--root", root, "--method", "raw", "--out",
              tmp_path / "o", "-q")
    line = one_line(res, 1)
    assert "sequence 0000 failed" in line and "0000.txt" in line and "0001.txt" not in line
    assert (tmp_path / "o" / "0001" / "frames.csv").is_file()


def test_case25_killed_cache_generation_leaves_no_temporary_folder(tiny_calib, tmp_path):
    cache = tmp_path / "cache"
    env = {"KITTISHAPE_CACHE": str(cache)}
    env_os = {k: v for k, v in os.environ.items() if k != "KITTISHAPE_ROOT"}
    proc = subprocess.Popen(spawn_args("complete", "--seq", 17, "--method", "raw", "--out",
                                       tmp_path / "o", "-q"), cwd=REPO,
                            env={**env_os, **env}, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120 and proc.poll() is None and not any(
                p.is_file() for p in cache.glob("sim-*/.0017.*/**/*")):
            time.sleep(0.02)
        assert proc.poll() is None, "the generation ended before it could be killed"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    (root,) = cache.glob("sim-*")
    assert list(root.glob(".0017.*"))  # what the killed generation left
    # the next use of the cache (here a sequence already there) clears it
    make_sequence(root, 17, 2, tiny_calib, cars=1)
    (root / "training" / "shapes" / "0017").mkdir(parents=True)
    (root / "training" / "shapes" / "0017" / "scene.json").write_text("{}")
    res = run("complete", "--seq", 17, "--tracks", "gt", "--method", "raw", "--out",
              tmp_path / "o2", "-q", env={**env, "KITTISHAPE_ROOT": None})
    assert res.exit_code == 0, res.output
    assert not list(root.glob(".0017.*"))


def test_case26_lock_of_a_live_pid_that_is_not_ours(tiny_root, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        (out / ".kittishape.lock").write_text(json.dumps(
            {"pid": sleeper.pid, "host": socket.gethostname(), "started": "2026-01-01T00:00:00"}))
        res = run(*base(tiny_root, out)[:-1])  # not quiet: the note is printed
    finally:
        sleeper.kill()
        sleeper.wait()
    assert res.exit_code == 0, res.output
    (line,) = [ln for ln in res.stderr.splitlines() if "lock" in ln]
    assert str(sleeper.pid) in line and "died" not in line and "alive" in line


def test_case27_duplicate_track_rows_warn_once_with_the_count(tiny_root, tmp_path):
    lines = [car_label(f, 7, 0.5 + 0.1 * f, 15.0 + 0.5 * f, score=5.0) for f in range(4)]
    trk = tmp_path / "trk.txt"
    trk.write_text("\n".join(lines + lines[1:3] + lines[2:3]) + "\n")  # 3 repeated rows
    res = run("complete", "--seq", 3, "--root", tiny_root, "--tracks", trk, "--method", "raw",
              "--out", tmp_path / "o", "-q")
    line = one_line(res, 0)
    assert "3 duplicate" in line and "trk.txt" in line


# ------------------------------------------------------------------ kill / interrupt trials
@pytest.fixture
def kill_root(tiny_calib, tmp_path) -> Path:
    """Sequence 0005: track 10 (first in every batch) leaves at frame 3, track 11 goes on to
    frame 63, so a run killed after 10 finished resumes 11 alone (60 frames of 11 left: time
    for the signal to land on a loaded machine, where 20 were sometimes done before it)."""
    root = make_sequence(tmp_path / "k", 5, 64, tiny_calib, cars=2)
    lab = root / "training" / "label_02" / "0005.txt"
    lab.write_text("".join(ln for ln in lab.read_text().splitlines(keepends=True)
                           if not (ln.split()[1] == "10" and int(ln.split()[0]) > 3)))
    return root


def shell_signals(argv: list[str]) -> list[str]:
    """``spawn_args``' command with the signals a shell gives a program: nothing blocked,
    Ctrl-C as KeyboardInterrupt, SIGTERM fatal. A child inherits ignored and blocked signals,
    and pytest's process (with the threads and libraries earlier tests left in it) is no
    shell."""
    prologue = ("import signal; signal.pthread_sigmask(signal.SIG_SETMASK, []); "
                "signal.signal(signal.SIGINT, signal.default_int_handler); "
                "signal.signal(signal.SIGTERM, signal.SIG_DFL); ")
    assert argv[1] == "-c"
    return [argv[0], "-c", prologue + argv[2], *argv[3:]]


def _signal_masks(pid: int) -> str:
    """The child's blocked and ignored signal masks (for a failure's message)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return "no /proc status"
    return " ".join(ln for ln in lines if ln.startswith(("SigBlk", "SigIgn")))


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM, signal.SIGINT])
def test_killed_then_rerun_is_byte_identical(kill_root, tmp_path, sig):
    """The shipped network: the resumed track 11 must take the batch row it had beside 10."""
    args = ["complete", "--seq", 5, "--root", kill_root, "--tracks", "gt", "-q"]
    res = run(*args, "--out", tmp_path / "ref")
    assert res.exit_code == 0, res.output
    for attempt in range(3):
        out = tmp_path / f"o{attempt}"
        seq = out / "0005"
        proc = subprocess.Popen(shell_signals(spawn_args(*args, "--out", out)), cwd=REPO,
                                start_new_session=True, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        try:
            t0 = time.monotonic()
            while proc.poll() is None and time.monotonic() - t0 < 240 and not (
                    seq / "0010" / "track.json").is_file():
                time.sleep(0.002)
            assert proc.poll() is None, "the run ended before it could be interrupted"
            # the writer is at most two frames behind the stream: with frame 40 of 11 not
            # written yet, 11 cannot finish before the signal lands (a loaded machine can
            # starve the figure thread that writes 10's track.json until later: try again)
            if (seq / "0011" / "000040.ply").is_file():
                continue
            masks = _signal_masks(proc.pid)
            proc.send_signal(sig)
            _, err = proc.communicate(timeout=60)
            break
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
    else:
        pytest.fail("in three runs the stream passed frame 40 before track 10 was written")
    assert not (seq / "0011" / "track.json").is_file(), masks  # stopped mid-way
    if sig == signal.SIGINT:
        assert proc.returncode == 130 and "interrupted" in err and "Traceback" not in err
    res = run(*args, "--out", out)
    assert res.exit_code == 0, res.output
    assert tree(out) == tree(tmp_path / "ref")
    assert not (out / ".kittishape.lock").exists()



@pytest.mark.slow
def test_workers_run_killed_with_its_process_group_then_rerun_is_byte_identical(kill_root,
                                                                               tmp_path):
    """A ``--workers 2`` run whose driver and workers are all killed at once (the whole
    process group), then run again serially: the serial run's files."""
    args = ["complete", "--seq", 5, "--root", kill_root, "--tracks", "gt", "--method",
            "accumulate", "--group-frames", 4, "-q"]
    assert run(*args, "--out", tmp_path / "ref").exit_code == 0
    out = tmp_path / "o"
    proc = subprocess.Popen(spawn_args(*args, "--out", out, "--workers", 2), cwd=REPO,
                            start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while proc.poll() is None and time.monotonic() - t0 < 240 and not any(
                (out / "0005").glob("*/track.json")):
            time.sleep(0.005)
        assert proc.poll() is None, "the run ended before it could be killed"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    assert not (out / "0005" / "frames.csv").exists()  # killed mid-run
    res = run(*args, "--out", out)
    assert res.exit_code == 0, res.output
    assert tree(out) == tree(tmp_path / "ref")

"""`--ray`: evaluation and training sweeps on a real Ray runtime (services/common/cluster.py).

Every Ray test runs a real runtime on this machine, no mocks: one joined by address (a
``ray start --head`` on 127.0.0.1), then one local runtime shared by the rest of the
module (each start costs seconds). The joined-cluster test comes first in the file:
its ``ray stop`` stops every Ray process of this user on the machine. Without Ray
installed the Ray tests skip (``make setup`` installs the cluster extra); the tests
that nothing imports Ray without ``--ray``, and that a missing Ray is a clear error,
run either way.
"""

from __future__ import annotations

import importlib.util
import ipaddress
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from services.common import cluster
from services.common.robot import ConfigError
from services.evaluate import EvalConfig, evaluate, trial_job, trial_jobs, trials_json
from services.policy.sweep import RunJob, sweep
from services.policy.train import TrainConfig

from conftest import REPO, free_loopback_port

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason=f"Ray is not installed (the cluster extra: {cluster.EXTRA}; make setup installs it)")

# A small evaluation: the shipped policy on 3 tasks of S1, fast backend (about a second a trial).
SUBSET = dict(method="proposed", scenarios=["S1"], trials=3, seed=0, cfg=EvalConfig(backend="fast"))
EVAL_ARGS = ["eval", "--method", "proposed", "--scenario", "S1", "--trials", "3", "--backend", "fast", "--no-progress"]


def _python(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300,
                          env={**os.environ, **env})


@pytest.fixture(scope="module")
def reference():
    """The subset through the local pool of 2 processes, before any Ray runtime: (results, trials)."""
    return evaluate(**SUBSET, workers=2, progress=False)


def _same(run, ref) -> None:
    """Two evaluations equal bit for bit: the table's figures, every trial, every trajectory."""
    (res, trials), (ref_res, ref_trials) = run, ref
    assert json.dumps(res) == json.dumps(ref_res)
    assert trials_json(trials) == trials_json(ref_trials)
    assert [t.trajectory for t in trials] == [t.trajectory for t in ref_trials]


# ---- without Ray -------------------------------------------------------------------------

def test_an_eval_without_ray_imports_no_ray():
    code = (f"import sys; from services.cli import main; rc = main({EVAL_ARGS + ['--trials', '1', '--workers', '1']!r}); "
            "print('RC', rc, 'ray' in sys.modules)")
    proc = _python(code)
    assert proc.returncode == 0, proc.stderr
    assert "RC 0 False" in proc.stdout


def test_a_missing_ray_names_the_extra_and_exits_2(tmp_path):
    """eval, ablation and bench: a one-line error naming the extra, exit 2, no traceback, nothing run."""
    code = ("import sys; sys.modules['ray'] = None\n"  # `import ray` fails as where it is not installed
            "from services.cli import main\n"
            f"print('RC', main({EVAL_ARGS + ['--ray']!r}))\n"
            f"print('RC', main(['ablation', '--ray', '--episodes', '1', '--out', {str(tmp_path / 'never')!r}]))\n"
            "print('RC', main(['bench', 'ray', '--quick']))\n")
    proc = _python(code)
    assert proc.stdout.count("RC 2") == 3, proc.stdout + proc.stderr
    errors = proc.stderr.strip().splitlines()
    assert len(errors) == 3 and all(cluster.EXTRA in e and e.startswith("error: ") for e in errors), proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "never").exists()


# ---- a cluster joined by address (first: its `ray stop` stops all of this user's Ray) -------

@needs_ray
def test_an_address_where_no_cluster_answers_is_refused_at_once():
    with pytest.raises(ConfigError, match="no Ray cluster answers at 127.0.0.1"):
        with cluster.runtime(f"127.0.0.1:{free_loopback_port()}"):
            pass


@needs_ray
def test_a_cluster_started_on_loopback_is_joined_by_address(reference):
    ray_bin = str(Path(sys.executable).with_name("ray"))
    port = free_loopback_port()
    env = {**os.environ, "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}  # Ray keeps 127.0.0.1 (docs/cluster.md)
    try:
        subprocess.run([ray_bin, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                        "--num-cpus", "2", "--include-dashboard", "false", "--disable-usage-stats"],
                       env=env, check=True, capture_output=True, timeout=120)
        with cluster.runtime(f"127.0.0.1:{port}") as executor:
            import ray

            assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
            assert ray.get_runtime_context().gcs_address == f"127.0.0.1:{port}"
            _same(evaluate(**SUBSET, progress=False, executor=executor), reference)
        assert not ray.is_initialized()  # left on exit
    finally:
        subprocess.run([ray_bin, "stop"], env=env, capture_output=True, timeout=120)


# ---- a local runtime, shared by the tests below --------------------------------------------

@pytest.fixture(scope="module")
def executor():
    with cluster.runtime(None, num_cpus=2) as ex:
        from ray import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[__name__])  # its jobs travel whole: tests/ is not on the workers' path
        yield ex


def _pid() -> int:
    return os.getpid()


@needs_ray
def test_the_local_runtime_stays_on_loopback(executor):
    """Ray's node and GCS addresses are 127.0.0.1, and every socket of this process and the
    runtime's processes (its GCS, raylet, workers: all started below this one) is bound to
    loopback and, where connected, connected to loopback."""
    import ray

    ray.get([ray.remote(_pid).remote() for _ in range(2)])  # the workers are up
    assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
    assert cluster.gcs_host(ray) == "127.0.0.1"
    sockets = _inet_sockets(_process_tree(os.getpid()))
    assert len(sockets) > 5  # the GCS, the raylet, the workers' servers and their connections
    outside = [(local, remote) for local, remote in sockets if not (_loopback(local) and _loopback(remote, True))]
    assert not outside


@needs_ray
def test_eval_through_ray_equals_eval_through_the_local_pool(executor, reference, tmp_path, capsys):
    _same(evaluate(**SUBSET, progress=False, executor=executor), reference)
    # the command: the same JSON and table (`--ray` uses the runtime this process holds)
    from services.cli import main

    assert main([*EVAL_ARGS, "--json", str(tmp_path / "local.json")]) == 0
    local_out = capsys.readouterr().out
    assert main([*EVAL_ARGS, "--ray", "--json", str(tmp_path / "ray.json")]) == 0
    ray_out = capsys.readouterr().out
    assert (tmp_path / "ray.json").read_bytes() == (tmp_path / "local.json").read_bytes()
    assert local_out.splitlines()[:3] == ray_out.splitlines()[:3] and "on Ray" in ray_out


def _trial_killed_once(item: tuple) -> object:
    """A trial job whose worker process kills itself (SIGKILL) the first time it runs task 1."""
    marker, job = item
    if job[1] == 1 and not os.path.exists(marker):
        Path(marker).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return trial_job(job)


@needs_ray
def test_a_killed_worker_is_retried_and_the_result_is_complete(executor, reference, tmp_path):
    import ray

    jobs = trial_jobs(**SUBSET)
    marker = tmp_path / "killed"
    trials = list(executor.map(_trial_killed_once, [(str(marker), job) for job in jobs]))
    assert marker.exists()  # a worker did die
    assert trials_json(trials) == trials_json(reference[1])
    no_retry = cluster.RayExecutor(ray, retries=0)
    marker.unlink()
    with pytest.raises(ray.exceptions.WorkerCrashedError):  # ... and it was the retry that saved it
        list(no_retry.map(_trial_killed_once, [(str(marker), job) for job in jobs]))


TINY = dict(episodes=4, envs=2, layouts=2, tasks_per_layout=2, learning_starts=50, max_steps=20, checkpoint_every=1000,
            sac=dict(hidden=32, batch_size=32, buffer_size=2000))  # a training run of a few seconds


def _run_files(out: Path) -> dict:
    """What a run produced, comparable across runs: the actor's weights, the metrics without
    the wall clock, the summary without its wall time, and the file names (tb's events
    files are named after host, pid and time)."""
    rows = [line.split(",") for line in (out / "metrics.csv").read_text().splitlines()]
    wall = rows[0].index("wall_s")
    summary = json.loads((out / "summary.json").read_text())
    return {"actor": _actor(out), "metrics": [r[:wall] + r[wall + 1:] for r in rows], "summary": {**summary, "wall_s": None},
            "files": sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and "tb" not in p.parts)}


def _actor(out: Path) -> list:
    from services.policy.networks import Policy

    return [t.tolist() for t in Policy.load(out).actor.state_dict().values()]


@needs_ray
def test_a_seed_sweep_through_ray_equals_the_local_one(executor, tmp_path, capsys):
    """``train --seeds 0,1`` one run after another here, and as Ray tasks on this node (written
    in place); seed 1 once more as if on another node (trained in a temporary directory
    there, its files sent back): the same runs."""
    from services.cli import main

    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(yaml.safe_dump(TINY))
    for where, extra in (("local", []), ("ray", ["--ray"])):
        assert main(["train", "--config", str(recipe), "--seeds", "0,1", "--out", str(tmp_path / where),
                     "--no-progress", *extra]) == 0
    assert capsys.readouterr().out.count('"episodes": 4') == 4
    import ray

    elsewhere = cluster.RayExecutor(ray)
    elsewhere.home = "another node"  # every node is this one here: pretend the driver is not
    cfg = TrainConfig.load(recipe).with_values({"seed": 1}).to_dict()
    sweep([RunJob(cfg, str(tmp_path / "sent" / "seed1"))], elsewhere, progress=False)
    for where, s in (("ray", 0), ("ray", 1), ("sent", 1)):
        assert _run_files(tmp_path / where / f"seed{s}") == _run_files(tmp_path / "local" / f"seed{s}")
    assert _actor(tmp_path / "local" / "seed0") != _actor(tmp_path / "local" / "seed1")
    assert (tmp_path / "sent" / "seed1" / "checkpoint.pt").is_file()  # a sent-back run can be resumed


# ---- sockets of a process tree (Linux /proc) -----------------------------------------------

def _process_tree(root: int) -> set[int]:
    """``root`` and every process started below it."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue  # gone meanwhile
    tree, grew = {root}, True
    while grew:
        new = {pid for pid, ppid in parent.items() if ppid in tree} - tree
        tree |= new
        grew = bool(new)
    return tree


def _inet_sockets(pids: set[int]) -> list[tuple[tuple[str, int], tuple[str, int]]]:
    """(local, remote) addresses of the TCP and UDP sockets the processes ``pids`` hold."""
    inodes = set()
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                try:
                    target = os.readlink(fd)
                except OSError:
                    continue
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    out = []
    for table in ("tcp", "tcp6", "udp", "udp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] in inodes:
                out.append((_address(fields[1]), _address(fields[2])))
    return out


def _address(text: str) -> tuple[str, int]:
    """/proc/net's ``HEX_IP:HEX_PORT`` (the IP in host-order 32-bit words) as (ip, port)."""
    ip, port = text.split(":")
    raw = b"".join(int(ip[i:i + 8], 16).to_bytes(4, "little") for i in range(0, len(ip), 8))
    return socket.inet_ntop(socket.AF_INET if len(raw) == 4 else socket.AF_INET6, raw), int(port, 16)


def _loopback(address: tuple[str, int], unspecified_ok: bool = False) -> bool:
    ip = ipaddress.ip_address(address[0])
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped:
        ip = ip.ipv4_mapped
    return ip.is_loopback or (unspecified_ok and ip.is_unspecified)

"""Runs never outlive their process as RUNNING: the liveness rules on real processes (fast), the store-wide command,
and ``kill -9`` of real jobs and sweeps followed by the next job, sweep or resume (slow)."""
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import psutil
import pytest
from mlflow.tracking import MlflowClient

from depthbench import tracking
from depthbench.tracking import process, stale
from tests.fake_store import fake_run
from depthbench.config.rules import problems
from depthbench.tracking import ensure_experiment
from tests.conftest import TINY, premade_store
from tests.servers import wait_for
from tests.helpers import finish, start

ME = process.here()


def _tags(pid, host=ME.host, started=None, pid_ns=ME.pid_ns, beat_ms=None, boot_id=ME.boot_id):
    return {process.HOST: host, process.PID: str(pid), process.PID_NS: pid_ns, process.BOOT_ID: boot_id,
            process.MACHINE_ID: ME.machine_id,
            process.STARTED: process.start_token(pid) if started is None else started,
            process.HEARTBEAT: str(int(time.time() * 1000) if beat_ms is None else beat_ms)}


def _gone(reason, last_ms):
    """What a host that judged the run gone says (it may be wrong: the run's process may live on)."""
    return lambda tags, start_ms: process.Verdict("gone", reason, last_ms)


def _exited_pid() -> int:
    """The pid of a real process that has run and been reaped."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


# -- the liveness rules, on real processes ----------------------------------------------------------------------
def test_this_process_is_alive_and_an_exited_one_is_gone():
    assert process.judge(process.identity_tags(), 0, 900).state == "alive"
    pid = _exited_pid()
    verdict = process.judge(_tags(pid, started="ticks:1"), 0, 900)
    assert verdict.state == "gone" and f"its process {pid} on {ME.host} no longer exists" == verdict.reason


def test_a_reused_pid_is_told_by_its_start_time():
    """A live pid whose process started at another time than the run's is another process now."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert process.judge(_tags(child.pid), 0, 900).state == "alive"
        verdict = process.judge(_tags(child.pid, started="ticks:1"), 0, 900)
        assert verdict.state == "gone" and "is another process now (its pid was reused" in verdict.reason
    finally:
        child.kill()
        child.wait()


def test_a_killed_process_not_yet_reaped_is_gone():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    tags = _tags(child.pid)
    os.kill(child.pid, signal.SIGKILL)
    try:
        wait_for(lambda: psutil.Process(child.pid).status() == psutil.STATUS_ZOMBIE, timeout=10, what="the zombie")
        verdict = process.judge(tags, 0, 900)
        assert verdict.state == "gone" and "has exited (a zombie its parent has not reaped)" in verdict.reason
    finally:
        child.wait()


def test_another_host_is_judged_by_its_heartbeat_age():
    now = int(time.time() * 1000)
    fresh = _tags(12345, host="node-7", started="ticks:99", beat_ms=now - 10_000)
    old = {**fresh, process.HEARTBEAT: str(now - 1_000_000)}
    assert process.judge(fresh, now - 3_600_000, 900, now_ms=now).state == "alive"
    verdict = process.judge(old, now - 3_600_000, 900, now_ms=now)
    assert verdict.state == "gone" and verdict.last_seen_ms == now - 1_000_000
    assert "no heartbeat from process 12345 on node-7 for 1000 s (the limit is 900 s: tracking.stale_after here)" \
        in verdict.reason
    # this host's name, another pid namespace (a container): its pids mean nothing here, the heartbeat decides
    other_ns = {**fresh, process.HOST: ME.host, process.PID_NS: "pid:[1]", process.PID: str(_exited_pid())}
    assert process.judge(other_ns, 0, 900, now_ms=now).state == "alive"
    assert process.judge({**other_ns, process.HEARTBEAT: str(now - 1_000_000)}, 0, 900, now_ms=now).state == "gone"


def test_a_run_without_process_tags_is_left_alone():
    verdict = process.judge({"host": ME.host}, 123, 900)
    assert verdict.state == "unknown" and "left alone" in verdict.reason


def test_a_run_of_another_boot_or_machine_is_judged_by_its_heartbeat_not_by_this_process_table():
    """Two machines may share a host name, and every host's first pid namespace has the same id: a pid of another
    boot (or machine, or a run that recorded neither) means nothing here, whatever this host's process table says."""
    now = int(time.time() * 1000)
    dead_here, alive_here = _exited_pid(), os.getpid()
    for other in ({process.BOOT_ID: "0b0e5a1d-another-boot"}, {process.MACHINE_ID: "another-machine"},
                  {process.BOOT_ID: None}):
        fresh = {k: v for k, v in {**_tags(dead_here, started="ticks:1", beat_ms=now - 10_000), **other}.items()
                 if v is not None}
        verdict = process.judge(fresh, 0, 900, now_ms=now)
        assert verdict.state == "alive", verdict  # its pid is gone here, but it runs on the other machine
        assert f"process {dead_here} on {ME.host} (another machine or boot of that name" in verdict.reason
        old = {**fresh, process.PID: str(alive_here), process.STARTED: ME.started,
               process.HEARTBEAT: str(now - 1_000_000)}
        assert process.judge(old, 0, 900, now_ms=now).state == "gone"  # this pid lives here: not the run's process
    assert process.judge(_tags(dead_here, started="ticks:1"), 0, 900).state == "gone"  # this boot: the table decides


def test_a_run_is_judged_by_its_own_heartbeat_interval_and_limit_not_the_readers():
    now = int(time.time() * 1000)
    slow = {**_tags(12345, host="node-7", started="ticks:99", beat_ms=now - 1_000_000), process.INTERVAL: "600"}
    verdict = process.judge(slow, 0, 900, now_ms=now)  # 1000 s without a beat: not 3 of its own 600 s beats
    assert verdict.state == "alive" and "beat 1000 s ago" in verdict.reason
    late = {**slow, process.HEARTBEAT: str(now - 2_000_000)}
    verdict = process.judge(late, 0, 900, now_ms=now)
    assert verdict.state == "gone" and "(the limit is 1800 s: 3 of the run's 600 s heartbeats)" in verdict.reason
    own = {**late, process.LIMIT: "3600"}
    assert process.judge(own, 0, 900, now_ms=now).state == "alive"
    verdict = process.judge(own, 0, 900, now_ms=now + 2_000_000)
    assert verdict.state == "gone" and "(the limit is 3600 s: the run's own tracking.stale_after)" in verdict.reason
    # a reader with a longer limit waits longer; one with a shorter limit never ends it sooner
    assert process.judge({**slow, process.LIMIT: "300"}, 0, 1200, now_ms=now).state == "alive"
    assert process.judge({**slow, process.INTERVAL: "1", process.LIMIT: "300"}, 0, 100, now_ms=now).state == "gone"


def test_the_command_ends_no_run_before_its_own_limit(tmp_path, capsys):
    uri = premade_store(tmp_path)
    run = fake_run(uri, outcome="RUNNING", epochs=2, eval_every=1, snapshots=False)
    client = MlflowClient(uri)
    for k, v in {process.HOST: "node-7", process.INTERVAL: "600", process.LIMIT: "1800",
                 process.HEARTBEAT: str(int(time.time() * 1000) - 1_000_000)}.items():
        client.set_tag(run, k, v)
    assert stale.main(["--tracking-uri", uri, "--stale-after", "100", "--end"]) == 0
    assert f"ALIVE    {run}" in capsys.readouterr().out and client.get_run(run).info.status == "RUNNING"


# a process that runs a run and ends it on a line on its stdin (or, with "die", dies the moment it began its end)
OWNER = """
import os, signal, sys
from mlflow.tracking import MlflowClient
from depthbench import tracking
with tracking.RunTracker(sys.argv[1], "depthbench", "owner", heartbeat=None) as tracker:
    print(tracker.run_id, flush=True)
    sys.stdin.readline()
    if sys.argv[2] == "die":  # killed between the two writes of its end (tracking.end_own_run)
        MlflowClient(sys.argv[1]).set_tag(tracker.run_id, tracking.ENDING, "FINISHED")
        os.kill(os.getpid(), signal.SIGKILL)
"""


def _owner(uri, how="end"):
    proc = subprocess.Popen([sys.executable, "-c", OWNER, uri, how], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    return proc, proc.stdout.readline().strip()


def test_a_run_its_process_ends_while_it_is_being_ended_stays_finished(tmp_path):
    """The compare-and-set: the reviewer reads the run RUNNING; its process ends it FINISHED and exits before the
    reviewer's KILLED lands (the second verdict, on the now-exited pid, is a real 'gone'). Its own end stands."""
    uri = premade_store(tmp_path)
    proc, run_id = _owner(uri)
    seen = []

    def verdict_of(tags, start_ms):  # the reviewer's second look comes as the run's process ends its run and exits
        proc.stdin.write("\n")
        proc.stdin.flush()
        assert proc.wait(timeout=60) == 0
        seen.append(process.judge(tags, start_ms, 900))
        return seen[-1]

    assert tracking.end_stale_run(uri, run_id, verdict_of, "the test") is None
    assert seen[0].state == "gone" and "no longer exists" in seen[0].reason
    r = MlflowClient(uri).get_run(run_id)
    assert r.info.status == "FINISHED" and r.data.tags[tracking.ENDING] == "FINISHED"
    assert not {tracking.STALE_REASON, "error", "stale.ended_by"} & r.data.tags.keys(), r.data.tags


def test_a_run_whose_process_died_as_it_ended_it_gets_the_end_it_chose(tmp_path):
    uri = premade_store(tmp_path)
    proc, run_id = _owner(uri, "die")
    proc.communicate("\n", timeout=60)
    assert proc.returncode == -signal.SIGKILL and MlflowClient(uri).get_run(run_id).info.status == "RUNNING"
    (ended,) = stale.end_stale(uri, "depthbench")
    r = MlflowClient(uri).get_run(run_id)
    assert r.info.status == "FINISHED" and "as FINISHED: the end its process had begun" in r.data.tags["stale.ended_by"]
    assert tracking.STALE_REASON not in r.data.tags and "no longer exists" in ended[1].reason


def _hidden_proc_prefix(hidepid: str) -> list[str]:
    """A command line that runs what follows with a /proc of its own that hides other users' processes (``hidepid``;
    ``gid=``: root's group 0 would see through it) and without CAP_SYS_PTRACE (which also sees through it)."""
    if os.geteuid() != 0 or not (shutil.which("unshare") and shutil.which("setpriv")):
        pytest.skip("hiding /proc entries needs root (a mount namespace with its own /proc), unshare and setpriv")
    return ["unshare", "-m", "sh", "-c", f"mount -t proc -o hidepid={hidepid},gid=65534 proc /proc && exec setpriv "
            "--bounding-set=-sys_ptrace --inh-caps=-sys_ptrace \"$@\"", "sh"]


@pytest.mark.parametrize("hidepid,seen", [("invisible", "is hidden from this user (/proc hidepid)"),
                                          ("noaccess", "cannot be read here (PermissionError")])
def test_a_live_run_whose_proc_entry_cannot_be_read_is_not_ended(tmp_path, hidepid, seen):
    """Another user's live process, whose /proc entry the reviewer may not read: its heartbeat decides (fresh: alive),
    while a run whose process the kernel says is gone is still ended."""
    prefix = _hidden_proc_prefix(hidepid)
    other = subprocess.Popen(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "sleep", "120"])
    try:
        uri = premade_store(tmp_path)
        live, dead = (fake_run(uri, seed=s, outcome="RUNNING", epochs=2, eval_every=1, snapshots=False) for s in (0, 1))
        client = MlflowClient(uri)
        wait_for(lambda: psutil.Process(other.pid).uids().real == 65534, timeout=10, what="the other user's process")
        for run, pid in ((live, other.pid), (dead, _exited_pid())):
            for k, v in _tags(pid).items():
                client.set_tag(run, k, v)
        done = subprocess.run([*prefix, sys.executable, "-m", "depthbench.tracking.stale", "--tracking-uri", uri,
                               "--end"], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
        assert f"ALIVE    {live}" in done.stdout, done.stdout
        assert f"its process here exists, but its /proc entry {seen}" in done.stdout
        assert f"GONE     {dead}" in done.stdout and "Ended 1 run(s)" in done.stdout, done.stdout
        assert client.get_run(live).info.status == "RUNNING" and client.get_run(dead).info.status == "KILLED"
    finally:
        other.kill()
        other.wait()


def test_the_heartbeat_is_rewritten_while_its_process_lives(tmp_path):
    uri = premade_store(tmp_path)
    with tracking.RunTracker(uri, "depthbench", "beating", heartbeat=0.2, stale_after=30) as tracker:
        client = MlflowClient(uri)
        tags = client.get_run(tracker.run_id).data.tags
        first = int(tags[process.HEARTBEAT])
        assert (tags[process.INTERVAL], tags[process.LIMIT]) == ("0.2", "30")  # what other hosts judge it by
        assert (tags[process.BOOT_ID], tags[process.MACHINE_ID]) == (ME.boot_id, ME.machine_id)
        wait_for(lambda: int(client.get_run(tracker.run_id).data.tags[process.HEARTBEAT]) > first, timeout=20,
                 what="a second heartbeat")
        assert client.get_run(tracker.run_id).data.tags[process.PID] == str(os.getpid())
        # another host ended it, misled by a heartbeat a store outage held back: the next beat takes it back
        misjudged = _gone("no heartbeat from process 1 on node-7", first)
        assert tracking.end_stale_run(uri, tracker.run_id, misjudged, "node-8")
        wait_for(lambda: client.get_run(tracker.run_id).info.status == "RUNNING", timeout=20, what="the revival")
    assert f"heartbeat-{tracker.run_id[:8]}" not in {t.name for t in threading.enumerate()}  # stopped with its run
    r = client.get_run(tracker.run_id)
    assert r.info.status == "FINISHED" and tracking.STALE_REASON not in r.data.tags and "error" not in r.data.tags
    assert "while its process still ran" in r.data.tags["stale.mistaken"]
    # judged gone just after it ended its run and exited: the run's own end stands
    late = _gone("its process 1 on vm no longer exists", first)
    assert not tracking.end_stale_run(uri, tracker.run_id, late, "node-8")
    assert client.get_run(tracker.run_id).info.status == "FINISHED"


def test_a_limit_under_three_heartbeats_is_refused(make_cfg):
    (found,) = problems(make_cfg("tracking.heartbeat_interval=60", "tracking.stale_after=100"))
    assert "tracking.stale_after=100" in found and "tracking.stale_after=900" in found


def test_the_command_lists_first_and_ends_only_with_end(tmp_path, capsys):
    """A RUNNING run whose (real, exited) process is gone, one of this live process, one made by another tool."""
    uri = premade_store(tmp_path)
    dead, alive, foreign = (fake_run(uri, seed=s, outcome="RUNNING", epochs=2, eval_every=1, snapshots=False)
                            for s in (0, 1, 2))
    client = MlflowClient(uri)
    pid = _exited_pid()
    client.set_tag(dead, process.PID, str(pid))
    for key in (process.HOST, process.PID, process.STARTED, process.PID_NS, process.HEARTBEAT):
        client.delete_tag(foreign, key)

    assert stale.main(["--tracking-uri", uri]) == 0
    out = capsys.readouterr().out
    assert f"GONE     {dead}" in out and f"process {pid} on {ME.host} no longer exists" in out
    assert f"ALIVE    {alive}" in out and f"UNKNOWN  {foreign}" in out
    assert "1 gone, 1 alive, 1 unknown (left alone). Dry run: nothing changed; add --end" in out
    assert {client.get_run(r).info.status for r in (dead, alive, foreign)} == {"RUNNING"}

    assert stale.main(["--tracking-uri", uri, "--end"]) == 0
    assert "Ended 1 run(s) as KILLED" in capsys.readouterr().out
    ended = client.get_run(dead)
    assert ended.info.status == "KILLED" and "no longer exists" in ended.data.tags[tracking.STALE_REASON]
    assert ended.data.tags["error"].startswith("stale: its process") and ended.info.end_time is not None
    assert f"process {os.getpid()} on {ME.host}" in ended.data.tags["stale.ended_by"]
    assert client.get_run(alive).info.status == client.get_run(foreign).info.status == "RUNNING"


def test_the_command_names_a_missing_store(tmp_path, caplog):
    assert stale.main(["--tracking-uri", f"sqlite:///{tmp_path / 'none.db'}"]) == 2
    assert "no MLflow store at" in caplog.text and not (tmp_path / "none.db").exists()


# -- kill -9 of real jobs and sweeps -----------------------------------------------------------------------------
# 12 epochs of 2 steps and no checkpoint until interrupted (checkpoint_every=0; SIGKILL interrupts nothing): every
# kill below comes before the first checkpoint, whenever it lands
JOB = [*TINY, "schedule.phases=[{start:0,end:12,lr:1e-3,batch_size:2}]", "schedule.snapshot_epochs=[]",
       "trainer.eval_every=4", "trainer.checkpoint_every=0", "trainer.threads=1", "trainer.precision=fp32",
       "tracking.system_metrics=false"]
OTHER_JOB = [*TINY, "schedule.phases=[{start:0,end:1,lr:1e-3,batch_size:2}]", "schedule.snapshot_epochs=[]",
             "trainer.seed=7", "trainer.threads=1", "trainer.precision=fp32", "tracking.system_metrics=false"]


def _kill_when(proc, text: str, count: int = 1) -> str:
    """Reads the job's output until ``text`` has appeared ``count`` times (the run exists in the store by then),
    then ``kill -9``; returns what it printed."""
    lines = []
    while sum(text in line for line in lines) < count:
        line = proc.stdout.readline()
        assert line or proc.poll() is None, "".join(lines)[-3000:]
        lines.append(line)
    proc.send_signal(signal.SIGKILL)
    rest, _ = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    return "".join(lines) + rest


def _runs(uri):
    client = MlflowClient(uri)
    return client, client.search_runs([client.get_experiment_by_name("depthbench").experiment_id])


def _killed_and_left_running(tmp_path, uri, *args, cache, text="MLflow run ", count=1):
    proc = start(tmp_path, *args, cache=cache)
    out = _kill_when(proc, text, count)
    assert not list((tmp_path / "checkpoints").glob("*.pt")), "a checkpoint before the kill: the test proves nothing"
    _, runs = _runs(uri)
    assert runs and all(r.info.status == "RUNNING" for r in runs), out[-3000:]  # what MLflow alone leaves behind
    return runs


@pytest.mark.slow
def test_kill_9_before_the_first_checkpoint_then_resume_leaves_one_finished_run(tmp_path, frame_cache):
    uri = premade_store(tmp_path)
    ensure_experiment(uri, "depthbench")
    (killed,) = _killed_and_left_running(tmp_path, uri, *JOB, cache=frame_cache)

    rc, out = finish(start(tmp_path, *JOB, "resume=true", cache=frame_cache))
    assert rc == 0, out[-3000:]
    assert "no checkpoint" in out and (f"run {killed.info.run_name} ({killed.info.run_id}) was RUNNING, but its "
                                       "process" in out)
    client, runs = _runs(uri)
    by_status = {s: [r for r in runs if r.info.status == s] for s in ("FINISHED", "KILLED", "RUNNING")}
    assert len(runs) == 2 and not by_status["RUNNING"], [(r.info.run_id, r.info.status) for r in runs]
    (done,), (old,) = by_status["FINISHED"], by_status["KILLED"]
    assert old.info.run_id == killed.info.run_id
    assert (f"its process {killed.data.tags[process.PID]} on {ME.host} no longer exists"
            == old.data.tags[tracking.STALE_REASON])
    assert old.data.tags[tracking.REPLACED_BY] == done.info.run_id  # the one live run of this configuration
    assert old.data.tags["config_digest"] == done.data.tags["config_digest"]


@pytest.mark.slow
def test_kill_9_then_any_later_job_ends_the_killed_run_as_killed(tmp_path, frame_cache):
    uri = premade_store(tmp_path)
    ensure_experiment(uri, "depthbench")
    (killed,) = _killed_and_left_running(tmp_path, uri, *JOB, cache=frame_cache)

    rc, out = finish(start(tmp_path, *OTHER_JOB, cache=frame_cache))  # another configuration
    assert rc == 0, out[-3000:]
    client = MlflowClient(uri)
    old = client.get_run(killed.info.run_id)
    assert old.info.status == "KILLED" and "no longer exists" in old.data.tags[tracking.STALE_REASON]
    assert tracking.REPLACED_BY not in old.data.tags  # nothing of its configuration ran since
    # ended at its last sign of life: its last heartbeat, or its start when that came later (the first heartbeat
    # is written a few ms before MLflow stamps the run's start)
    assert old.info.end_time == max(int(old.data.tags[process.HEARTBEAT]), old.info.start_time)
    _, runs = _runs(uri)
    assert sorted(r.info.status for r in runs) == ["FINISHED", "KILLED"]


@pytest.mark.slow
def test_kill_9_of_a_sweeps_launcher_then_a_job_then_the_sweep_resumed(tmp_path, frame_cache):
    """The launching ``python -m depthbench -m`` process killed while its first job trains (basic launcher: the
    job dies with it): the next job ends the parent and that job KILLED; the sweep rerun with resume=true names
    the killed parent's replacement and ends FINISHED, with nothing left RUNNING."""
    uri = premade_store(tmp_path)
    ensure_experiment(uri, "depthbench")
    sweep = ["-m", *JOB, "trainer.seed=0,1", "report.auto=false"]
    runs = _killed_and_left_running(tmp_path, uri, *sweep, cache=frame_cache)
    (parent,) = [r for r in runs if r.data.tags.get("sweep") == "true"]
    (child,) = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]

    rc, out = finish(start(tmp_path, *OTHER_JOB, cache=frame_cache))
    assert rc == 0, out[-3000:]
    client = MlflowClient(uri)
    for r in (parent, child):
        ended = client.get_run(r.info.run_id)
        assert ended.info.status == "KILLED" and "no longer exists" in ended.data.tags[tracking.STALE_REASON]

    rc, out = finish(start(tmp_path, *sweep, "resume=true", cache=frame_cache))
    assert rc == 0, out[-3000:]
    _, runs = _runs(uri)
    assert not [r for r in runs if r.info.status == "RUNNING"]
    (new_parent,) = [r for r in runs if r.data.tags.get("sweep") == "true" and r.info.run_id != parent.info.run_id]
    assert new_parent.info.status == "FINISHED"
    assert client.get_run(parent.info.run_id).data.tags[tracking.REPLACED_BY] == new_parent.info.run_id
    new_children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == new_parent.info.run_id]
    assert sorted(r.info.status for r in new_children) == ["FINISHED", "FINISHED"]
    (same_config,) = [r for r in new_children if r.data.tags["config_digest"] == child.data.tags["config_digest"]]
    assert client.get_run(child.info.run_id).data.tags[tracking.REPLACED_BY] == same_config.info.run_id


def test_the_report_ends_a_stale_run_before_it_reads_the_store(tmp_path, capsys):
    from depthbench.report.__main__ import main as report

    uri = premade_store(tmp_path)
    fake_run(uri, seed=0, epochs=2, eval_every=1, snapshots=False)
    dead = fake_run(uri, seed=1, outcome="RUNNING", epochs=2, eval_every=1, snapshots=False)
    MlflowClient(uri).set_tag(dead, process.PID, str(_exited_pid()))
    assert report(["--tracking-uri", uri, "--out", str(tmp_path / "report")]) == 0
    r = MlflowClient(uri).get_run(dead)
    assert r.info.status == "KILLED" and "no longer exists" in r.data.tags[tracking.STALE_REASON]
    assert "stale: its process" in (tmp_path / "report" / "README.md").read_text()  # listed with its reason

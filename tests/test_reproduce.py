"""`ccrig reproduce`: every stage in parallel processes, tables, curves; a rerun resumes."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import pytest
from conftest import processes_marked, wait_until_gone

from ccrig_data.errors import CcrigError
from ccrig_train.configs import ReproduceConfig
from ccrig_train.reproduce import reproduce

TINY = {
    "episodes": 16,
    "horizon": 8,
    "vae_steps": 6,
    "rl_steps": 20,
    "eval_episodes": 4,
    "seeds": (0, 1),
    "curve_points": 2,
    "finetune_episodes": 2,
    "finetune_evals": 1,
    "hidden": (16, 16),
    "vae_batch": 8,
}


@pytest.mark.slow
def test_parallel_reproduction_writes_every_result_and_a_rerun_skips_all(tmp_path, capfd):
    config = ReproduceConfig(
        out=str(tmp_path / "results"),
        envs=("nav2d",),
        scale="cpu",
        device="cpu",
        threads=1,
        jobs=2,
        overrides=TINY,
    )
    reproduce(config)
    first = capfd.readouterr().out
    out = tmp_path / "results" / "nav2d"
    results = json.loads((out / "results.json").read_text())["results"]
    for method in ("ccrig", "rig", "oracle"):
        for stage in ("offline", "finetuned"):
            assert len(results[method][stage]) == 2  # one metrics dict per seed
            assert all("mean" in r["distance"] for r in results[method][stage])
    assert set(results) == {"random", "still", "ccrig", "rig", "oracle"}
    for name in ("table.md", "curves.png", "offline_curves.png", "samples.png"):
        assert (out / name).is_file(), name
    assert "| still | - |" in (out / "table.md").read_text()
    assert "offline-rl oracle seed 1" in first and " s\n" in first  # stages print wall times
    timing = json.loads((out / "results.json").read_text())
    assert timing["wall_s"] > 0 and timing["sittings"] == 1
    stages = [s["stage"] for s in timing["stages"]]
    assert any(s.startswith("offline-rl oracle seed 1") for s in stages)
    assert any(s.startswith("eval rl-oracle-s1") for s in stages)

    # Each stage decides in itself whether it is complete, the same in a pool's process as
    # inline: the reruns go inline (jobs 1), without starting two processes each time.
    inline = dataclasses.replace(config, jobs=1)
    reproduce(inline)  # everything is complete: no stage runs again
    second = capfd.readouterr().out
    assert "..." not in second
    again = json.loads((out / "results.json").read_text())
    assert again["results"] == results
    assert again["sittings"] == 1 and again["stages"] == timing["stages"]  # nothing ran this time

    # --offpolicy adds only the finetunes from untrained networks (and their evaluations)
    reproduce(dataclasses.replace(inline, offpolicy=True))
    third = capfd.readouterr().out
    ran = [line for line in third.splitlines() if line.endswith("...")]
    assert ran and all("scratch" in line for line in ran), ran
    written = json.loads((out / "results.json").read_text())
    final = written["results"]
    for method in ("ccrig", "rig", "oracle"):
        assert final[method]["finetuned"] == results[method]["finetuned"]
        assert len(final[method]["finetuned from scratch"]) == 2
    assert (out / "offpolicy.png").is_file()
    # the figure's numbers are in results.json: per method and start, each seed's curve
    drawn = written["curves"]["offpolicy.png"]["runs"]
    starts = ("offline-pretrained", "from scratch")
    assert set(drawn) == {f"{m}: {start}" for m in ("ccrig", "rig", "oracle") for start in starts}
    with open(out / "work" / "rl-rig-s1-scratch-ft" / "curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert drawn["rig: from scratch"]["distance"][1] == [float(r["policy/distance"]) for r in rows]
    assert drawn["rig: from scratch"]["step"] == [int(r["step"]) for r in rows]
    assert set(written["curves"]) == {"offline_curves.png", "curves.png", "offpolicy.png"}
    assert "| ccrig | finetuned from scratch |" in (out / "table.md").read_text()
    assert json.loads((out / "results.json").read_text())["sittings"] == 2

    # the table without --offpolicy again: the from-scratch sitting ran none of its stages
    reproduce(inline)
    plain = json.loads((out / "results.json").read_text())
    assert plain["sittings"] == 1 and plain["stages"] == timing["stages"]


# `kill` while the pool is still starting its workers: the SIGTERM is sent from inside the start
# of the second worker (the standard library's spawn, wrapped).
KILL_WHILE_STARTING = """
import os, signal, multiprocessing.context as context
start = context.SpawnProcess._Popen
def popen(process, started=[]):
    started.append(process)
    if len(started) == 2:
        os.kill(os.getpid(), signal.SIGTERM)
    return start(process)
context.SpawnProcess._Popen = staticmethod(popen)
"""


# A stage that turns the interrupt into an error of its own (as a stage's cleanup can): its
# worker must still exit, or Pool.terminate, which signals each worker once, waits for it forever.
SWALLOWING_STAGE = """
import os, pathlib, time
def stage(seconds):
    pathlib.Path(os.environ["STAGE_STARTED"], str(os.getpid())).touch()
    try:
        time.sleep(seconds)
    except KeyboardInterrupt:
        raise RuntimeError("stopped while cleaning up")
"""


@pytest.mark.parametrize("when", ["starting", "running", "swallowed"])
def test_killing_reproduce_stops_its_worker_processes(when, tmp_path):
    """`kill` of a reproduce running stages in parallel must not leave orphans behind (they
    would hold their datasets' writer locks against the next run), also when it comes while
    the pool is still starting its workers, and when a stage makes an error of the interrupt."""
    import os
    import secrets
    import signal
    import subprocess
    import sys
    import time

    (tmp_path / "swallowing.py").write_text(SWALLOWING_STAGE)
    started = tmp_path / "started"
    started.mkdir()
    code = KILL_WHILE_STARTING if when == "starting" else ""
    code += "import time; from ccrig_train.jobs import in_processes as run\n"
    if when == "swallowed":
        code += "from swallowing import stage\nrun(2, [(stage, 120), (stage, 120)])"
    else:
        code += "run(2, [(time.sleep, 120), (time.sleep, 120)])"
    token = secrets.token_hex(8)
    path = os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])
    env = os.environ | {"CCRIG_TEST_MARK": token, "STAGE_STARTED": str(started)}
    env["PYTHONPATH"] = path
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.DEVNULL)
    if when != "starting":
        deadline, workers = time.monotonic() + 60, []
        while len(workers) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
            # spawn's resource tracker is a child too; the pool workers run spawn_main
            workers = [p for p in processes_marked(token) if b"spawn_main" in _cmdline(p)]
        assert len(workers) == 2
        while when == "swallowed" and len(list(started.iterdir())) < 2:
            assert time.monotonic() < deadline, "the stages did not start"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
    try:
        returncode = proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        returncode = None  # hung: what is left is killed below
    # a stopped worker may still be exiting (a real stage's torch runs slow atexit hooks; CI,
    # under load, still had one 0.5 s after reproduce had exited): give it time
    alive = wait_until_gone(token, 10)
    for pid in alive:  # leave no sleeper behind when this fails
        os.kill(pid, signal.SIGKILL)
    assert returncode not in (None, 0), f"reproduce exited with {returncode} (None: it hung)"
    assert not alive, f"processes {alive} outlived their reproduce"


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def test_a_stage_starts_when_the_stages_it_needs_are_done_and_others_fill_the_cores(tmp_path):
    """reproduce's oracle runs need no VAE: they must run while the VAEs train, and a pixel
    method's run must wait for its VAE (call 2 needs call 0; call 1 needs nothing). Call 0 ends
    only once call 1 has run (or after 60 s), and each call returns the clock when it ended, so
    no margin is guessed: a loaded machine that starts call 1's process late only waits longer.
    The clock is the monotonic one: with `date`'s wall clock, call 2 once read 0.1 ms before
    call 0 on a loaded VM, though it started only after call 0's process had exited."""
    import subprocess
    import sys

    from ccrig_train.jobs import in_processes

    mark = str(tmp_path / "call-1-ran")
    clock = "import time; print(time.monotonic())"
    waits = f"import os, time\nfor _ in range(1200):\n    if os.path.exists({mark!r}): break\n"
    waits += f"    time.sleep(0.05)\nassert os.path.exists({mark!r})\n"
    calls = [
        (subprocess.check_output, [sys.executable, "-c", waits + clock]),
        (subprocess.check_output, [sys.executable, "-c", f"open({mark!r}, 'w'); {clock}"]),
        (subprocess.check_output, [sys.executable, "-c", clock]),
    ]
    ended, free, after = map(float, in_processes(2, calls, [set(), set(), {0}]))
    assert free <= ended <= after  # call 1 beside call 0; call 2 only once call 0 was done
    with pytest.raises(ValueError, match=r"calls \[0, 1\] wait on a cycle"):
        in_processes(1, calls, [{1}, {0}, set()])
    with pytest.raises(ValueError, match="does not exist"):
        in_processes(1, calls, [{3}, set(), set()])


def test_calls_run_in_priority_order_among_those_ready_inline_too():
    """reproduce lists offline runs before the finetunes that need them and evaluations last:
    the order of `calls` is priority, not dependency. Inline, call 0 (which needs call 2) must
    wait for it while call 1 runs first; the results come back in call order."""
    from ccrig_train.jobs import in_processes

    ran: list[str] = []
    calls = [(ran.append, "needs 2"), (ran.append, "first"), (ran.append, "needed")]
    assert in_processes(1, calls, [{2}, set(), set()]) == [None, None, None]
    assert ran == ["first", "needed", "needs 2"]


def test_a_freed_process_takes_the_earliest_ready_call_not_the_first_queued():
    """Call 2 needs call 0 and comes before call 3, which needs nothing: when call 0 ends, call
    2 must take its process. Queued in the pool from the start, call 3 took it (reproduce's
    last CC-RIG run then waited for the oracle's and ran alone at the end)."""
    import subprocess
    import sys

    from ccrig_train.jobs import in_processes

    clock = [sys.executable, "-c", "import time; print(time.monotonic())"]  # see the test above
    calls = [
        (subprocess.check_output, ["sleep", "1"]),
        (subprocess.check_output, ["sleep", "3"]),
        (subprocess.check_output, clock),
        (subprocess.check_output, clock),
    ]
    *_, needed, filler = in_processes(2, calls, [set(), set(), {0}, set()])
    assert float(needed) < float(filler)


@pytest.mark.slow
def test_parallel_stages_that_finish_leave_no_traceback():
    """Workers that finished must exit on their own: terminating them raised the SIGTERM
    handler's KeyboardInterrupt in their atexit hooks (torch has slow ones), printing tracebacks after a clean run."""
    import subprocess
    import sys

    code = "from ccrig_train.jobs import in_processes as run; "
    code += "print(run(2, [(exec, 'import torch'), (exec, 'import torch')]))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "[None, None]"
    assert "Traceback" not in done.stderr, done.stderr


def test_an_evaluation_overwritten_by_hand_is_not_reused(tmp_path):
    from ccrig_train.configs import EvalConfig
    from ccrig_train.reproduce import _same_eval

    config = EvalConfig(run=str(tmp_path), env="pusher", episodes=50, seed=1000)
    path = tmp_path / "eval_pusher.json"
    assert not _same_eval(path, config)
    path.write_text(json.dumps({"config": {"env": "pusher", "episodes": 2, "seed": 1000}}))
    assert not _same_eval(path, config)  # a quick 2-episode `ccrig eval` replaced it
    path.write_text(json.dumps({"config": {"env": "pusher", "episodes": 50, "seed": 1000}}))
    assert _same_eval(path, config)


@pytest.mark.parametrize(("flag", "value"), [("--methods", "rig,oracle,rig"), ("--seeds", "0,1,0")])
def test_a_method_or_seed_given_twice_is_a_one_line_refusal(tmp_path, flag, value):
    """Twice the same method or seed would run two stages on one run dir at once."""
    from conftest import ccrig_cli

    out = tmp_path / "results"
    result = ccrig_cli("reproduce", "--env", "nav2d", "--out", out, flag, value)
    assert result.returncode == 2, result.stdout + result.stderr
    assert f"{flag} names one twice" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_vae_per_seed_trains_each_seed_its_own_vae_and_a_switch_refuses_up_front(tmp_path):
    """The table's ± can hold the representation's spread: seed s's policy runs on a VAE of
    seed s. Switching the flag on a work dir refuses before any stage runs, losing nothing."""
    from safetensors.torch import load_file

    out, work = tmp_path / "results", tmp_path / "work"
    shared = ReproduceConfig(
        out=str(out),
        envs=("nav2d",),
        scale="cpu",
        methods=("ccrig",),
        finetune=False,
        device="cpu",
        threads=1,
        work=str(work),
        overrides=TINY,
    )
    reproduce(shared)
    runs = work / "nav2d"
    assert "the seeds share one CC-VAE" in (out / "nav2d" / "table.md").read_text()
    before = (out / "nav2d" / "results.json").read_bytes()
    per_seed = dataclasses.replace(shared, vae_per_seed=True)
    with pytest.raises(CcrigError, match="rl-ccrig-s1 was trained on the VAE .*ccvae, .*--work"):
        reproduce(per_seed)
    assert not (runs / "ccvae-s1").exists()  # refused before training a VAE it would not use
    assert (out / "nav2d" / "results.json").read_bytes() == before

    (runs / "rl-ccrig-s1").rename(tmp_path / "moved-away")  # what the refusal suggests
    seed0 = {p: p.stat().st_mtime_ns for p in (runs / "rl-ccrig-s0").rglob("*") if p.is_file()}
    reproduce(per_seed)
    assert seed0 == {p: p.stat().st_mtime_ns for p in seed0}  # seed 0's VAE is the shared one
    for seed, vae in ((0, "ccvae"), (1, "ccvae-s1")):
        assert json.loads((runs / vae / "config.json").read_text())["seed"] == seed
        trained_on = json.loads((runs / f"rl-ccrig-s{seed}" / "config.json").read_text())["vae"]
        assert Path(trained_on) == runs / vae
    weights = [
        load_file(next((runs / v).glob("**/model.safetensors"))) for v in ("ccvae", "ccvae-s1")
    ]
    assert any(not weights[0][k].equal(weights[1][k]) for k in weights[0])
    assert set(json.loads((out / "nav2d" / "vae_report.json").read_text())) == {"ccvae", "ccvae-s1"}
    assert "each seed trains its own CC-VAE" in (out / "nav2d" / "table.md").read_text()

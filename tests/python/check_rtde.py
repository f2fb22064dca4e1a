"""Drives the simulated cell with the PyPI `ur-rtde` clients (pinned in scripts/requirements.txt),
unchanged, exactly as one would drive a UR e-Series controller.

usage: check_rtde.py HOST EXPECT_JSON OUT_DIR
EXPECT_JSON: {"q": [6 floats], "tcp": [6 floats]} (the sim's initial joint positions and the
forward kinematics of them). Prints one JSON line of measurements; exits non-zero on the first
failed check (with the reason on stderr).
"""
import csv
import json
import math
import os
import sys
import time

import rtde_control
import rtde_io
import rtde_receive


def fail(msg):
    print(f"check_rtde: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def main():
    host, expect, out_dir = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3]
    report = {}
    r = rtde_receive.RTDEReceiveInterface(host)
    if not r.isConnected():
        fail("receive interface not connected")

    # Receive: every sample's timestamp advances by one 2 ms controller cycle.
    rec = os.path.join(out_dir, "receive.csv")
    r.startFileRecording(rec, ["timestamp", "actual_q", "actual_TCP_pose"])
    time.sleep(1.0)
    r.stopFileRecording()
    with open(rec) as f:
        rows = list(csv.DictReader(f))
    ts = [float(row["timestamp"]) for row in rows]
    if len(ts) < 300:
        fail(f"only {len(ts)} samples recorded in 1 s at 500 Hz")
    diffs = [b - a for a, b in zip(ts, ts[1:])]
    # ur_rtde's recorder samples the client's latest state on its own ~500 Hz thread, so a step
    # can repeat (0) or skip (4 ms) a package: when its sampling instants fall near the package
    # arrivals (a phase that varies from run to run) that happens on many steps, and a stall of
    # this shared VM (bench/README.md: the guest stalls for milliseconds now and then) skips
    # more. Seen in clean CI runs on this VM: 67 % and 87 % of steps exactly one cycle, one 6 ms
    # step — each with a mean of exactly one cycle. What the server must show: every step whole
    # 2 ms cycles, the mean one cycle per sample (a server that skipped or doubled cycles fails
    # it), most steps exactly one (a server repeating each package fails that), and steps over
    # 4 ms rare. On 2026-12-20, two clean CI runs on this VM: 10 of 419 steps of 6 ms
    # (2.4 %), then 460 samples in 1 s with a mean step of 2.11 ms: the recorder thread, not the
    # server, fell behind. So the limits are 10 %: a server that doubles, halves or repeats
    # cycles still fails them; whole cycles is the exact check.
    off_grid = [d for d in diffs if abs(d / 0.002 - round(d / 0.002)) > 1e-6]
    long_steps = [d for d in diffs if d > 0.004 + 1e-6]
    one_cycle = sum(1 for d in diffs if abs(d - 0.002) < 1e-6)
    mean_step = (ts[-1] - ts[0]) / (len(ts) - 1)
    report["samples_1s"] = len(ts)
    report["steps_off_2ms_grid"] = len(off_grid)
    report["steps_over_4ms"] = len(long_steps)
    report["steps_exactly_2ms_fraction"] = one_cycle / len(diffs)
    report["mean_step_s"] = mean_step
    if off_grid:
        fail(f"{len(off_grid)} timestamp steps are not whole 2 ms cycles (e.g. {off_grid[:5]})")
    if len(long_steps) > 0.10 * len(diffs):
        fail(f"{len(long_steps)} of {len(diffs)} timestamp steps are longer than 4 ms (e.g. {long_steps[:5]})")
    if one_cycle / len(diffs) < 0.5 or abs(mean_step - 0.002) > 0.0002:
        fail(f"timestamps do not advance 2 ms per sample: {one_cycle}/{len(diffs)} exact, mean {mean_step}")

    q = r.getActualQ()
    tcp = r.getActualTCPPose()
    report["q0"] = q
    report["tcp0"] = tcp
    if max(abs(a - b) for a, b in zip(q, expect["q"])) > 1e-9:
        fail(f"actual_q {q} != initial {expect['q']}")
    if max(abs(a - b) for a, b in zip(tcp[:3], expect["tcp"][:3])) > 1e-9:
        fail(f"actual_TCP_pose {tcp} != FK {expect['tcp']}")

    # Control: servoJ for 2 s towards a target reached by a 1 s ramp, then hold.
    c = rtde_control.RTDEControlInterface(host)
    if not c.isProgramRunning():
        fail("control script is not running after RTDEControlInterface connected")
    delta = [0.10, -0.08, 0.12, 0.10, -0.10, 0.15]
    target = [a + d for a, d in zip(q, delta)]
    n = 1000
    for i in range(n):
        t0 = c.initPeriod()
        s = min(1.0, (i + 1) / 500.0)
        cmd = [a + s * d for a, d in zip(q, delta)]
        if not c.servoJ(cmd, 0.5, 0.5, 0.002, 0.1, 300):
            fail(f"servoJ refused at step {i}")
        c.waitPeriod(t0)
    q_end = r.getActualQ()
    err = max(abs(a - b) for a, b in zip(q_end, target))
    report["servoj_final_error_rad"] = err
    if err > 1e-3:
        fail(f"after 2 s of servoJ actual_q is {err:.4f} rad from the target")
    if r.isProtectiveStopped():
        fail("protective stop during a smooth servoJ ramp")

    # servoStop: the arm comes to rest where it is.
    # Move again, then stop mid-motion.
    for i in range(100):
        t0 = c.initPeriod()
        cmd = [a - (i + 1) / 500.0 * d for a, d in zip(target, delta)]
        c.servoJ(cmd, 0.5, 0.5, 0.002, 0.1, 300)
        c.waitPeriod(t0)
    c.servoStop(10.0)
    time.sleep(0.3)
    qd = r.getActualQd()
    q_a = r.getActualQ()
    time.sleep(0.1)
    q_b = r.getActualQ()
    report["after_servostop_max_qd"] = max(abs(v) for v in qd)
    if max(abs(v) for v in qd) > 1e-6 or max(abs(a - b) for a, b in zip(q_a, q_b)) > 1e-9:
        fail(f"arm still moving after servoStop: qd {qd}")
    c.stopScript()
    time.sleep(0.1)
    report["program_running_after_stopScript"] = c.isProgramRunning()
    if c.isProgramRunning():
        fail("program still running after stopScript")
    c.disconnect()

    # IO: a standard digital output set through RTDEIOInterface reads back through receive.
    io = rtde_io.RTDEIOInterface(host)
    for state in (True, False, True):
        if not io.setStandardDigitalOut(3, state):
            fail("setStandardDigitalOut returned false")
        time.sleep(0.05)
        got = r.getDigitalOutState(3)
        if got != state:
            fail(f"digital output 3 reads {got}, set {state}")
    report["digital_out_bits"] = r.getActualDigitalOutputBits()
    io.disconnect()
    r.disconnect()
    print(json.dumps(report))


if __name__ == "__main__":
    main()

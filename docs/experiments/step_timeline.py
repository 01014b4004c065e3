#!/usr/bin/env python3
"""Where one `bench fabric` configuration's steps spend their time, from the processes' logs.

Run the bench with debug logs for one configuration, the robot's (the bench process's own) on
stderr, then this script with the bench's process id (the middle part of the spawned processes'
log files' names in the temporary directory) and the robot's log:

    RUST_LOG=verispace_cli=debug VERISPACE_CHILD_LOG=debug cargo run --release --bin verispace \
        -- bench fabric --json --k 8 --replicas 4 --steps 100 2> robot.log
    python3 docs/experiments/step_timeline.py PID robot.log

Every process logs with the same wall clock, so the differences between their timestamps are
the hops between them. It prints, over the steps that every process logged, the median and the
range of each interval, in milliseconds, with the instruments' own costs taken off.
"""

import glob
import os
import re
import statistics
import sys
import tempfile
from datetime import datetime

SAMPLER_MS = 20.0
PER_CANDIDATE_MS = 5.0

ANSI = re.compile(r"\x1b\[[0-9;]*m")


def millis(stamp):
    return datetime.strptime(stamp[:26], "%Y-%m-%dT%H:%M:%S.%f").timestamp() * 1e3


def events(pid, robot_log):
    """Each step's events: name -> timestamp in ms."""
    steps = {}
    for line in open(robot_log):
        line = ANSI.sub("", line)
        step = re.search(r"step=(\d+)", line)
        if not step:
            continue
        e = steps.setdefault(int(step.group(1)), {})
        if "observation published" in line:
            put_ms = float(re.search(r"put_ms=([\d.]+)", line).group(1))
            e["robot put done"] = millis(line)
            e["robot put"] = millis(line) - put_ms
        elif "action received" in line:
            e["robot action"] = millis(line)
    pattern = os.path.join(tempfile.gettempdir(), "verispace-logs", f"*-{pid}-*.log")
    files = glob.glob(pattern)
    if not files:
        sys.exit(f"no logs match {pattern}")
    for path in files:
        process = os.path.basename(path).split(f"-{pid}-")[0]
        for line in open(path):
            line = ANSI.sub("", line)
            step = re.search(r"step=(\d+)", line)
            if not step or " zenoh" in line:
                continue
            at = millis(line)
            e = steps.setdefault(int(step.group(1)), {})
            if "observation received" in line:
                e[f"{process} observation"] = at
            elif "proposal ready" in line:
                e["proposal ready"] = at
            elif "candidates received" in line:
                e["coordinator candidates"] = at
            elif "action published" in line:
                e["action published"] = at
            elif "scored score_ms" in line:
                score_ms = float(re.search(r"score_ms=([\d.]+)", line).group(1))
                n = int(re.search(r" n=(\d+)", line).group(1))
                e.setdefault("shares", []).append((at - score_ms, at, n))
    return steps


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    intervals = {}
    for e in events(sys.argv[1], sys.argv[2]).values():
        needed = ["robot put", "robot action", "sampler observation", "proposal ready",
                  "coordinator candidates", "action published", "shares"]
        if any(k not in e for k in needed):
            continue
        if not e["robot put"] < e["sampler observation"] < e["robot action"]:
            sys.exit("the robot's log and the processes' logs come from different runs")
        shares = e["shares"]
        started = [s for s, _, _ in shares]
        last_done = max(done for _, done, _ in shares)
        slowest = max(done - start - n * PER_CANDIDATE_MS for start, done, n in shares)
        row = {
            "step, on the robot's clock": e["robot action"] - e["robot put"],
            "the robot's put (a copy per subscriber)": e["robot put done"] - e["robot put"],
            "robot's put to the sampler's observation decoded":
                e["sampler observation"] - e["robot put"],
            "sampler: observation decoded to proposal ready, less 20 ms":
                e["proposal ready"] - e["sampler observation"] - SAMPLER_MS,
            "proposal ready to the coordinator's receipt of the candidates":
                e["coordinator candidates"] - e["proposal ready"],
            "proposal ready to the first replica's scoring start":
                min(started) - e["proposal ready"],
            "proposal ready to the last replica's scoring start":
                max(started) - e["proposal ready"],
            "the slowest replica's scoring, less its instrument's cost": slowest,
            "last score done to action published": e["action published"] - last_done,
            "action published to the robot's receipt": e["robot action"] - e["action published"],
        }
        for name, value in row.items():
            intervals.setdefault(name, []).append(value)
    if not intervals:
        sys.exit("no step was logged by every process (run the bench with VERISPACE_CHILD_LOG=debug)")
    for name, values in intervals.items():
        values.sort()
        print(f"{name:66s} p50 {statistics.median(values):7.3f}"
              f"  min {values[0]:7.3f}  max {values[-1]:7.3f}")
    print(f"{len(next(iter(intervals.values())))} steps")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Runs one command alternately on the system's lavapipe and on a private Mesa prefix (see
BENCHMARKS.md, "Mesa 25 from bookworm-backports"), and reports for every run the wall time, the
run's own CPU time and the CPU time that other processes used meanwhile (busy time from
/proc/stat minus the run's own), so runs disturbed by other load can be set aside.

    scripts/lavapipe_ab.py [--rounds N] [--prefix /opt/mesa25] [--grep TEXT] -- COMMAND...

Output: one JSON object per run on stdout (mesa = "system" or "prefix", round, wall_s,
own_cpu_s, others_cpu_s, loadavg, driver_info lines and the command's output lines that contain
TEXT, default "linearize" or "time:"). Linux only. Never used by CI.
"""
import argparse
import json
import os
import resource
import subprocess
import time


def busy_seconds():
    with open("/proc/stat") as f:
        v = list(map(int, f.readline().split()[1:]))
    # user nice system idle iowait irq softirq steal
    return (v[0] + v[1] + v[2] + v[5] + v[6] + v[7]) / os.sysconf("SC_CLK_TCK")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--prefix", default="/opt/mesa25")
    ap.add_argument("--grep", action="append")
    ap.add_argument("command", nargs="+")
    a = ap.parse_args()
    keep = a.grep or ["linearize", "time:"]
    system_icd = "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json"
    envs = {
        "system": {"VK_ICD_FILENAMES": system_icd},
        "prefix": {
            "VK_ICD_FILENAMES": os.path.join(a.prefix, "lvp_icd.x86_64.json"),
            "LD_LIBRARY_PATH": os.path.join(a.prefix, "usr/lib/x86_64-linux-gnu"),
        },
    }
    xdg = os.environ.get("XDG_RUNTIME_DIR") or "/tmp"
    for rnd in range(a.rounds):
        for name, extra in envs.items():
            env = dict(os.environ, XDG_RUNTIME_DIR=xdg, **extra)
            with open("/proc/loadavg") as f:
                load = f.read().split()[:3]
            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            b0, t0 = busy_seconds(), time.time()
            out = subprocess.run(a.command, env=env, capture_output=True, text=True).stdout
            wall = time.time() - t0
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            own = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
            lines = out.splitlines()
            rec = {
                "mesa": name,
                "round": rnd,
                "wall_s": round(wall, 2),
                "own_cpu_s": round(own, 2),
                "others_cpu_s": round(busy_seconds() - b0 - own, 2),
                "loadavg": load,
                "driver_info": [l.strip() for l in lines if "driver_info" in l],
                "lines": [l for l in lines if any(k in l for k in keep)],
            }
            print(json.dumps(rec), flush=True)


if __name__ == "__main__":
    main()

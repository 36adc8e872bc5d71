"""Copy a sweep's completed runs into a results tree for committing: summary.json, metrics.jsonl
gzipped, and the sweep's recorded command, with every path made relative to the results tree.

    python experiments/collect.py runs/control results/control

A run dir <src>/<env>/<method>/seed<k> becomes <dst>/<env>/<method>/seed<k>; runs that did not
complete are left out, and so are copies already collected (a sweep folder seeded with the results
tree holds them, with metrics.jsonl.gz in place of metrics.jsonl). The copies hold no path of this
machine, so a later `sweep.py --out <dst>` with the same grid skips them as completed and runs only
the rest.
"""

import argparse
import gzip
import json
import os
import shutil
import sys


def collect(src_dir: str, dst_dir: str) -> str:
    """Copy one run dir if it completed; say which it was: "copied", "already collected", "incomplete"."""
    try:
        with open(os.path.join(src_dir, "summary.json")) as f:
            summary = json.load(f)
    except (OSError, ValueError):
        return "incomplete"
    metrics = os.path.join(src_dir, "metrics.jsonl")
    if summary.get("completed") and not os.path.isfile(metrics) and os.path.isfile(metrics + ".gz"):
        return "already collected"
    if not summary.get("completed") or not os.path.isfile(metrics):
        return "incomplete"
    os.makedirs(dst_dir, exist_ok=True)
    summary["args"] = {**summary["args"], "run_dir": dst_dir, "resume": None}
    with open(os.path.join(dst_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    with open(metrics, "rb") as raw, open(os.path.join(dst_dir, "metrics.jsonl.gz"), "wb") as out:
        with gzip.GzipFile(fileobj=out, mode="wb", mtime=0) as packed:  # mtime 0: the same bytes every time
            shutil.copyfileobj(raw, packed)
    command_path = os.path.join(src_dir, "sweep_command.json")
    if os.path.isfile(command_path):
        with open(command_path) as f:
            command = json.load(f)["command"]
        flags = command[2:]
        if "--run-dir" in flags:
            flags[flags.index("--run-dir") + 1] = dst_dir
        with open(os.path.join(dst_dir, "sweep_command.json"), "w") as f:
            json.dump({"command": ["python", os.path.basename(command[1]), *flags]}, f)
    return "copied"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("src", help="a sweep's --out")
    parser.add_argument("dst", help="the results tree (a path relative to the repo root)")
    args = parser.parse_args()
    if not os.path.isdir(args.src):
        sys.exit(f"error: {args.src} is not a folder")
    counts = {"copied": 0, "already collected": 0, "incomplete": 0}
    for path, dirs, files in sorted(os.walk(args.src)):
        dirs.sort()
        if "summary.json" in files:
            counts[collect(path, os.path.join(args.dst, os.path.relpath(path, args.src)))] += 1
    print(f"collect: {counts['copied']} completed runs copied into {args.dst}; "
          f"{counts['already collected']} already collected and {counts['incomplete']} not completed, left out")
    return 0


if __name__ == "__main__":
    sys.exit(main())

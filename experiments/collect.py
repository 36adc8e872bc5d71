"""Copy a sweep's completed runs into a results tree for committing: summary.json, metrics.jsonl
gzipped, and the sweep's recorded command, with every path made relative to the results tree.

    python experiments/collect.py runs/control results/control

A run dir <src>/<env>/<method>/seed<k> becomes <dst>/<env>/<method>/seed<k>; runs that did not
complete are left out, and so are copies already collected (a sweep folder seeded with the results
tree holds them, with metrics.jsonl.gz in place of metrics.jsonl). A run whose copy in <dst> already
has the same bytes is counted apart and not rewritten; a <dst> run dir that holds another copy (another
run, or the same one rerun) is never replaced: the command refuses, in one line and before copying
anything, naming it. The copies hold no path of this machine, so a later `sweep.py --out <dst>` with the same
grid skips them as completed and runs only the rest.

    python experiments/collect.py runs/control-diagnostics results/control --replace-reproduced

replaces a copy in <dst> with the rerun of the same run only where the rerun reproduces it: every field of every
metrics row of the copy in <dst> holds the same value in the rerun's (timing fields aside; the rerun may add fields,
such as new diagnostics), as `reference_runs.py --compare-grids` checks. Any other copy is still refused.
"""

import argparse
import gzip
import io
import json
import os
import sys
import tempfile

from aggregate import RunFileError, read_metrics
from reference_runs import reproduces
from sweep import SummaryError, fail, read_summary


def plan(src_dir: str, dst_dir: str, replace_reproduced: bool = False) -> tuple:
    """(what a run dir is, the files its copy holds): "copy", "unchanged" (<dst> already holds the same
    bytes), "different" (<dst> holds another copy), "reproduced" (with replace_reproduced: <dst> holds a copy whose
    metrics rows this run reproduces), "already collected", "incomplete"."""
    try:
        summary = read_summary(src_dir)
    except SummaryError:
        return "incomplete", {}
    metrics = os.path.join(src_dir, "metrics.jsonl")
    if summary.get("completed") and not os.path.isfile(metrics) and os.path.isfile(metrics + ".gz"):
        return "already collected", {}
    if not summary.get("completed") or not os.path.isfile(metrics):
        return "incomplete", {}
    summary["args"] = {**summary["args"], "run_dir": dst_dir, "resume": None}
    files = {"summary.json": json.dumps(summary, indent=2).encode()}
    packed = io.BytesIO()
    with open(metrics, "rb") as raw, gzip.GzipFile("metrics.jsonl.gz", "wb", fileobj=packed, mtime=0) as out:
        out.write(raw.read())  # mtime 0: the same bytes every time
    files["metrics.jsonl.gz"] = packed.getvalue()
    command_path = os.path.join(src_dir, "sweep_command.json")
    if os.path.isfile(command_path):
        with open(command_path) as f:
            command = json.load(f)["command"]
        flags = command[2:]
        if "--run-dir" in flags:
            flags[flags.index("--run-dir") + 1] = dst_dir
        files["sweep_command.json"] = json.dumps({"command": ["python", os.path.basename(command[1]), *flags]}).encode()
    names = ("summary.json", "metrics.jsonl.gz", "metrics.jsonl", "checkpoint.pt", "sweep_command.json")
    found = {name: read_bytes(os.path.join(dst_dir, name)) for name in names}
    if all(found[name] == data for name, data in files.items()):
        return "unchanged", files
    if all(data is None for data in found.values()):
        return "copy", files
    collected = found["metrics.jsonl.gz"] is not None and found["metrics.jsonl"] is None and found["checkpoint.pt"] is None
    if replace_reproduced and collected:
        try:
            if reproduces(read_metrics(os.path.join(dst_dir, "metrics.jsonl.gz")), read_metrics(metrics)):
                return "reproduced", files
        except RunFileError:  # a damaged copy is not one this run reproduces
            pass
    return "different", files


def unwritable(dst_dir: str, names, checked: dict):
    """Why the files `names` cannot be written into dst_dir (a file where a folder of its path should be, a read-only
    disk), or None. It finds out by making and removing an empty folder in the nearest folder that exists;
    checked caches that answer per folder."""
    path = os.path.abspath(dst_dir)
    while not os.path.lexists(path) and os.path.dirname(path) != path:
        path = os.path.dirname(path)
    if not os.path.isdir(path):
        return f"{path} is a file, where {dst_dir} needs a folder"
    folders = [name for name in names if os.path.isdir(os.path.join(dst_dir, name))]
    if folders:
        return f"{os.path.join(dst_dir, folders[0])} is a folder"
    if path not in checked:
        try:
            os.rmdir(tempfile.mkdtemp(prefix=".write-check-", dir=path))
            checked[path] = None
        except OSError as error:
            checked[path] = f"cannot write in {path} ({error.strerror or error})"
    return checked[path]


def write(dst_dir: str, files: dict) -> None:
    os.makedirs(dst_dir, exist_ok=True)
    for name, data in files.items():
        with open(os.path.join(dst_dir, name), "wb") as f:
            f.write(data)


def read_bytes(path: str) -> bytes | None:
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError:
        return None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("src", help="a sweep's --out")
    parser.add_argument("dst", help="the results tree (a path relative to the repo root)")
    parser.add_argument(
        "--replace-reproduced",
        action="store_true",
        help="replace a copy in dst whose every metrics field the rerun holds with the same value (timing aside)",
    )
    args = parser.parse_args()
    if not os.path.isdir(args.src):
        fail(f"{args.src} is not a folder")
    if os.path.lexists(args.dst) and not os.path.isdir(args.dst):
        fail(f"{args.dst} is a file, not a folder")
    counts, plans = {"copied": 0, "reproduced": 0, "unchanged": 0, "already collected": 0, "incomplete": 0}, []
    for path, dirs, files in sorted(os.walk(args.src)):
        dirs.sort()
        if "summary.json" in files:
            dst_dir = os.path.join(args.dst, os.path.relpath(path, args.src))
            plans.append((path, dst_dir, *plan(path, dst_dir, args.replace_reproduced)))
    different = [(src_dir, dst_dir) for src_dir, dst_dir, state, _ in plans if state == "different"]
    if different:
        more = f" (and {len(different) - 1} more)" if len(different) > 1 else ""
        fail(
            f"{different[0][1]} already holds another copy of a run than {different[0][0]}{more}: "
            "nothing copied; move it away to replace it"
            + ("" if args.replace_reproduced else " (or --replace-reproduced, if this is a rerun of it)")
        )
    # Every copy's place is checked before the first is written: a failure halfway would leave part of a sweep copied.
    checked = {}
    blocked = [
        (dst_dir, why)
        for _, dst_dir, state, files in plans
        if state in ("copy", "reproduced")
        for why in [unwritable(dst_dir, files, checked)]
        if why
    ]
    if blocked:
        more = f" (and {len(blocked) - 1} more)" if len(blocked) > 1 else ""
        fail(f"cannot copy into {blocked[0][0]}: {blocked[0][1]}{more}; nothing copied")
    for src_dir, dst_dir, state, files in plans:
        if state in ("copy", "reproduced"):
            write(dst_dir, files)
        counts["copied" if state == "copy" else state] += 1
    replaced = f" ({counts['reproduced']} more replaced the copies they reproduce)" if args.replace_reproduced else ""
    print(
        f"collect: {counts['copied']} completed runs copied into {args.dst}{replaced}; {counts['unchanged']} already there "
        f"unchanged, {counts['already collected']} already collected and {counts['incomplete']} not completed, "
        "left out"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

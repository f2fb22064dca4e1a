"""`hitch-ray`: demonstration episodes as Ray tasks, one `hitch demos` run per seed.

    hitch-ray demos --episodes N --seed S --out DIR [--config F] [--no-pull] [--address ADDR] [--hitch BIN]

Every episode depends on its seed alone, so seed S + i runs anywhere as
`hitch demos --episodes 1 --seed S+i`, on one core; the driver gathers the episode directories
into DIR under the names `hitch demos` gives them (episode_0000, …) and writes the same
`manifest.json`. With no address it starts a local Ray instance (one task per CPU); with a
cluster address (`ray://host:10001` or `host:6379`) the same command spreads over the cluster,
whose nodes need the repository built at the same path.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def default_hitch() -> str:
    for p in (REPO / "target/release/hitch", REPO / "target/debug/hitch"):
        if p.is_file():
            return str(p)
    raise SystemExit("no hitch binary: cargo build --release -p hitch")


def run_one(hitch: str, verb: str, seed: int, args: list[str], workdir: str) -> dict:
    """One seed: `hitch <verb>` with one episode into a scratch directory; returns its summary."""
    out = Path(workdir) / f"seed_{seed}"
    shutil.rmtree(out, ignore_errors=True)
    cmd = [hitch, verb, "--episodes", "1", "--seed", str(seed), "--out", str(out), "--workers", "1", *args]
    t0 = time.time()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    m_path = out / "manifest.json"
    if not m_path.is_file():
        return {"seed": seed, "error": f"exit {p.returncode}: {p.stderr[-2000:]}", "dir": str(out)}
    m = json.loads(m_path.read_text())
    return {"seed": seed, "manifest": m, "dir": str(out), "wall_s": time.time() - t0, "exit": p.returncode}


def gather(results: list[dict], first_seed: int, out: Path) -> dict:
    """The per-seed directories as one `hitch demos` directory."""
    out.mkdir(parents=True, exist_ok=True)
    manifest = {"format": "robohitch-demos", "version": 2, "seed": first_seed, "episodes": [], "errors": []}
    for r in sorted(results, key=lambda r: r["seed"]):
        i = r["seed"] - first_seed
        name = f"episode_{i:04d}"
        if "error" in r or not r["manifest"]["episodes"]:
            manifest["errors"].append([i, r.get("error") or str(r["manifest"].get("errors"))])
            continue
        src = Path(r["dir"]) / r["manifest"]["episodes"][0]["dir"]
        dst = out / name
        shutil.rmtree(dst, ignore_errors=True)
        shutil.move(str(src), str(dst))
        ep_path = dst / "episode.json"
        ep = json.loads(ep_path.read_text())
        ep["summary"]["episode"] = i
        ep["summary"]["dir"] = name
        ep_path.write_text(json.dumps(ep, indent=2))
        s = r["manifest"]["episodes"][0]
        s["episode"], s["dir"] = i, name
        manifest["episodes"].append(s)
    tmp = out / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2))
    tmp.rename(out / "manifest.json")
    return manifest


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="hitch-ray", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="verb", required=True)
    for verb in ("demos",):
        p = sub.add_parser(verb)
        p.add_argument("--episodes", dest="n", type=int, required=True)
        p.add_argument("--seed", type=int, default=1)
        p.add_argument("--out", type=Path, required=True)
        p.add_argument("--config", default="configs/sim.toml")
        p.add_argument("--no-pull", action="store_true")
        p.add_argument("--address", help="a Ray cluster to use (default: start a local instance)")
        p.add_argument("--hitch", help="the hitch binary (default: target/release/hitch)")
        p.add_argument("--num-cpus", type=int, help="local instance size (default: every CPU)")
    a = ap.parse_args(argv)
    import ray

    hitch = a.hitch or default_hitch()
    extra = ["--config", a.config] + (["--no-pull"] if a.no_pull else [])
    if a.address:
        ray.init(address=a.address, log_to_driver=False)
    else:
        ray.init(num_cpus=a.num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False)
    task = ray.remote(num_cpus=1)(run_one)
    work = tempfile.mkdtemp(prefix="hitch-ray-", dir=str(a.out.parent) if a.out.parent.exists() else None)
    t0 = time.time()
    refs = [task.remote(hitch, a.verb, a.seed + i, extra, work) for i in range(a.n)]
    results = []
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        results.append(ray.get(done[0]))
        el = time.time() - t0
        print(f"\r{len(results)}/{a.n} episodes, {el:.0f} s elapsed, ~{el / len(results) * (a.n - len(results)):.0f} s left ", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    ray.shutdown()
    m = gather(results, a.seed, a.out)
    shutil.rmtree(work, ignore_errors=True)
    ok = sum(1 for e in m["episodes"] if e["formed"] and e.get("holds") is not False)
    print(json.dumps({"episodes": len(m["episodes"]), "formed_and_holds": ok, "errors": m["errors"], "wall_s": round(time.time() - t0, 1)}))
    return 0 if not m["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())

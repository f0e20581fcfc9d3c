"""Scale of the ``data=files`` source: validate + build a generated dataset, then the store.

    python benchmarks/bench_files.py                      # 50,000 recordings (~10 M rows)
    python benchmarks/bench_files.py --recordings 2000    # a quick check

The dataset: ``--recordings`` recordings of 20 s at 10 Hz (seconds since 1970 with +-5 ms
jitter, so the snapped time step is exercised), ``--agents`` agents each driving along a lane
for a random part of the recording (about 200 rows per recording in all with 3 agents), 10 %
of the speeds null (derived from positions), on ``--maps`` maps of 100 straight lanes with
successors to lanes outside the map (a cropped map). Splits by ``split_fractions``.

Timed (seconds, wall clock): writing the files (in a child process, outside the peak), ``validate`` (reading + validating the tracks
and lanes once), ``build`` (``FilesSource.build()``: validation again plus the recordings),
``store`` (``mpf_train.data.store.get_or_build``, which builds the source once more, then
packs and writes the store). Peak memory: ``resource.getrusage(RUSAGE_SELF).ru_maxrss`` after
each phase. The last line printed is one JSON object with every figure.
Targets: validate + build <= 300 s and peak <= 6 GB at 50,000 recordings on 2 cores.
"""
from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # ru_maxrss is KiB on Linux


def generate(path: Path, n_rec: int, n_agents: int, n_maps: int, seed: int) -> int:
    """Write tracks.parquet + lanes.parquet under ``path`` (vectorised); returns the rows."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(seed)
    frames, n_lanes, lane_len = 201, 100, 2000.0
    G = n_rec * n_agents
    length = rng.integers(40, 95, G)  # frames per track: ~67 on average
    start = (rng.random(G) * (frames - length + 1)).astype(np.int64)
    g = np.repeat(np.arange(G), length)
    k = np.arange(len(g)) - np.repeat(np.cumsum(length) - length, length) + start[g]
    rec = g // n_agents
    lane = rng.integers(0, n_lanes, G)
    v = rng.uniform(5.0, 15.0, G)
    x0 = rng.uniform(0.0, lane_len - 15.0 * 20.0, G)
    n = len(g)
    t = 1.7e9 + rec * 30.0 + k * 0.1 + rng.uniform(-0.005, 0.005, n)
    x = x0[g] + v[g] * k * 0.1 + rng.normal(0, 0.02, n)
    y = 4.0 * lane[g] + rng.normal(0, 0.02, n)
    speed = v[g] + rng.normal(0, 0.1, n)
    speed[rng.random(n) < 0.1] = np.nan

    def strings(idx: np.ndarray, names: list[str]):
        return pa.DictionaryArray.from_arrays(pa.array(idx.astype(np.int32)), pa.array(names)).cast(pa.string())

    rec_names = [f"rec{i:07d}" for i in range(n_rec)]
    tracks = pa.table({
        "recording": strings(rec, rec_names),
        "map": strings(rec % n_maps, [f"city{m}" for m in range(n_maps)]),
        "agent": strings(g % n_agents, [f"agent{a}" for a in range(n_agents)]),
        "t": t, "x": x, "y": y, "heading": rng.normal(0, 0.01, n),
        "speed": pa.array(speed, mask=np.isnan(speed)),
        "agent_type": strings(np.zeros(n, np.int64), ["vehicle"]),
        "length": np.full(n, 4.5), "width": np.full(n, 1.9),
    })
    path.mkdir(parents=True, exist_ok=True)
    pq.write_table(tracks, path / "tracks.parquet", row_group_size=1 << 20)
    lanes = {"map": [], "lane": [], "x": [], "y": [], "speed_limit": [], "successors": []}
    for m in range(n_maps):
        for i in range(n_lanes):
            lanes["map"].append(f"city{m}")
            lanes["lane"].append(f"l{i}")
            lanes["x"].append(list(np.linspace(-100.0, lane_len + 100.0, 12)))
            lanes["y"].append([4.0 * i] * 12)
            lanes["speed_limit"].append(13.89)
            lanes["successors"].append([f"outside{i}"])  # cropped: the next lane is not in the file
    lane_types = {"x": pa.list_(pa.float64()), "y": pa.list_(pa.float64()), "successors": pa.list_(pa.string())}
    pq.write_table(pa.table({c: pa.array(vals, type=lane_types.get(c)) for c, vals in lanes.items()}), path / "lanes.parquet")
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recordings", type=int, default=50_000)
    ap.add_argument("--agents", type=int, default=3)
    ap.add_argument("--maps", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dir", type=str, default=None, help="work folder (default: a temporary one, removed after)")
    ap.add_argument("--no-store", action="store_true", help="skip the store build")
    args = ap.parse_args()

    from mpf_train.data.files_source import FilesSource
    from mpf_train.data.validate_files import read_table, validate_lanes, validate_tracks

    work = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="bench_files_"))
    out: dict = {"recordings": args.recordings, "agents_per_recording": args.agents, "maps": args.maps}
    try:
        data = work / "data"
        t0 = time.perf_counter()
        # in a child process, so that the generator's memory is not in this process's peak
        import multiprocessing as mp
        import pyarrow.parquet as pq

        proc = mp.get_context("fork").Process(target=generate, args=(data, args.recordings, args.agents, args.maps, args.seed))
        proc.start()
        proc.join()
        if proc.exitcode != 0:
            raise SystemExit(f"generating the dataset failed (exit code {proc.exitcode})")
        out["rows"] = pq.ParquetFile(data / "tracks.parquet").metadata.num_rows
        out["generate_s"] = round(time.perf_counter() - t0, 2)
        out["peak_gb_after_generate"] = round(peak_gb(), 3)
        print(f"generated {out['rows']:,} rows in {out['generate_s']} s", flush=True)

        src = FilesSource(path=data, dt=0.5, split_fractions={"train": 0.8, "val": 0.1, "test": 0.1})
        t0 = time.perf_counter()
        validate_lanes(read_table(data / "lanes.parquet", "lanes"), data / "lanes.parquet", 13.89, 3.5)
        cols = validate_tracks(read_table(data / "tracks.parquet", "tracks"), data / "tracks.parquet")
        out["validate_s"] = round(time.perf_counter() - t0, 2)
        out["file_dt"] = cols.dt
        del cols
        out["peak_gb_after_validate"] = round(peak_gb(), 3)
        print(f"validate: {out['validate_s']} s (dt {out['file_dt']} s), peak {out['peak_gb_after_validate']} GB", flush=True)

        t0 = time.perf_counter()
        splits = src.build()
        out["build_s"] = round(time.perf_counter() - t0, 2)
        out["built_recordings"] = {k: len(v.recordings) for k, v in splits.items()}
        del splits
        out["validate_plus_build_s"] = round(out["validate_s"] + out["build_s"], 2)
        out["peak_gb_after_build"] = round(peak_gb(), 3)
        print(f"build: {out['build_s']} s, peak {out['peak_gb_after_build']} GB", flush=True)

        if not args.no_store:
            from mpf_train.data.store import get_or_build

            t0 = time.perf_counter()
            try:
                store = get_or_build(src, work / "store", verify=False)
                out["store_s"] = round(time.perf_counter() - t0, 2)
                out["store_scenes"] = {k: int(v["scenes"]) for k, v in store.stats().items()}
                out["store_successors_outside_map"] = int(store.stats()["train"].get("lane_successors_outside_map", -1))
            except Exception as exc:  # report, do not hide: the figure is then missing
                out["store_error"] = f"{type(exc).__name__}: {exc}"[:300]
            out["peak_gb_after_store"] = round(peak_gb(), 3)
            print(f"store: {out.get('store_s', 'failed')} s, peak {out['peak_gb_after_store']} GB", flush=True)
        out["peak_gb"] = round(peak_gb(), 3)
    finally:
        if not args.dir:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()

"""Checks a `flowret export --format lerobot` dataset against the root it came from.

    python lerobot_check.py EXPORT_DIR ROOT [--load]

Always: the layout LeRobot v3.0 reads, with pyarrow alone (info.json's keys and features,
every feature a data column of the type `datasets` maps it to, the episodes' columns and
ranges, tasks.parquet's pandas index, stats.json's keys).
With --load: `lerobot`'s own `LeRobotDataset` loads the folder, and every frame is compared
with the root's frames table: the picture decodes to the same pixels, the action and state are
equal, episodes are contiguous runs of one source episode.
Prints one JSON object of counts; exits non-zero on the first mismatch.
"""

import glob
import io
import json
import os
import sys

import pyarrow as pa
import pyarrow.parquet as pq

STATS_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
INFO_KEYS = {
    "codebase_version", "fps", "features", "data_path", "video_path", "chunks_size",
    "splits", "total_episodes", "total_frames", "total_tasks",
}
EPISODE_COLUMNS = {
    "episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
    "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
    "meta/episodes/file_index",
}


def fail(msg):
    print(f"lerobot_check: {msg}", file=sys.stderr)
    sys.exit(1)


def expected_type(ft):
    """The Arrow type `datasets` stores a LeRobot feature as."""
    if ft["dtype"] == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    value = {"float32": pa.float32(), "int64": pa.int64(), "string": pa.string()}[ft["dtype"]]
    shape = list(ft["shape"])
    if shape == [1]:
        return value
    if len(shape) == 1:
        return pa.list_(value, shape[0])
    t = value
    for _ in shape:
        t = pa.list_(t)
    return t


def layout(export):
    info = json.load(open(os.path.join(export, "meta/info.json")))
    missing = INFO_KEYS - set(info)
    if missing:
        fail(f"info.json lacks {sorted(missing)}")
    if info["codebase_version"] != "v3.0":
        fail(f"codebase_version {info['codebase_version']}")
    files = sorted(glob.glob(os.path.join(export, "data/*/*.parquet")))
    if not files:
        fail("no data files")
    rows = 0
    for f in files:
        schema = pq.read_schema(f)
        if set(schema.names) != set(info["features"]):
            fail(f"{f}: columns {sorted(schema.names)} against features {sorted(info['features'])}")
        for name, ft in info["features"].items():
            got = schema.field(name).type
            if got != expected_type(ft):
                fail(f"{f}: {name} is {got}, LeRobot's {ft} is stored as {expected_type(ft)}")
        rows += pq.ParquetFile(f).metadata.num_rows
    if rows != info["total_frames"]:
        fail(f"{rows} data rows, info.json says {info['total_frames']}")
    eps = pa.concat_tables(
        [pq.read_table(f) for f in sorted(glob.glob(os.path.join(export, "meta/episodes/*/*.parquet")))]
    )
    if not EPISODE_COLUMNS <= set(eps.column_names):
        fail(f"episodes lack {sorted(EPISODE_COLUMNS - set(eps.column_names))}")
    if eps.num_rows != info["total_episodes"]:
        fail(f"{eps.num_rows} episodes, info.json says {info['total_episodes']}")
    e = eps.to_pydict()
    at = 0
    for i in range(eps.num_rows):
        if e["episode_index"][i] != i or e["dataset_from_index"][i] != at:
            fail(f"episode {i}: index {e['episode_index'][i]} from {e['dataset_from_index'][i]}, expected {i} from {at}")
        at = e["dataset_to_index"][i]
        if at - e["dataset_from_index"][i] != e["length"][i]:
            fail(f"episode {i}: length {e['length'][i]} against its range")
    if at != info["total_frames"]:
        fail(f"episodes end at {at}, info.json has {info['total_frames']} frames")
    tasks = pq.read_table(os.path.join(export, "meta/tasks.parquet"))
    pandas = json.loads(tasks.schema.metadata[b"pandas"])
    if len(pandas["index_columns"]) != 1 or pandas["index_columns"][0] not in tasks.column_names:
        fail(f"tasks.parquet's pandas index is {pandas['index_columns']}")
    if "task_index" not in tasks.column_names or tasks.num_rows != info["total_tasks"]:
        fail("tasks.parquet lacks task_index or holds another number of tasks")
    stats = json.load(open(os.path.join(export, "meta/stats.json")))
    for name, s in stats.items():
        if set(s) != STATS_KEYS:
            fail(f"stats of {name}: keys {sorted(s)}")
    return info, eps.num_rows, len(files)


def frames_index(root):
    """(dataset, split, episode_id, step) -> (picture bytes, action, state) of every frames row."""
    out = {}
    for f in glob.glob(os.path.join(root, "frames/dataset=*/*.parquet")):
        dataset = os.path.basename(os.path.dirname(f)).split("=", 1)[1]
        t = pq.read_table(f)
        camera = [n for n in t.column_names if pa.types.is_struct(t.schema.field(n).type)][0]
        d = t.select(["split", "episode_id", "step", "action", "state", camera]).to_pydict()
        for i in range(t.num_rows):
            key = (dataset, d["split"][i], d["episode_id"][i], d["step"][i])
            out[key] = (d[camera][i]["bytes"], d["action"][i], d["state"][i])
    return out


def flows_index(root):
    """(dataset, split, episode_id, step) -> the stored flow field as (H, W, 2) float32."""
    import numpy as np
    out = {}
    for f in glob.glob(os.path.join(root, "flows/dataset=*/*.parquet")):
        dataset = os.path.basename(os.path.dirname(f)).split("=", 1)[1]
        t = pq.read_table(f, columns=["split", "episode_id", "step", "height", "width", "flow"])
        d = t.select(["split", "episode_id", "step", "height", "width"]).to_pydict()
        flow = t.column("flow").combine_chunks()
        values = flow.values.to_numpy(zero_copy_only=False).astype(np.float32)
        n = len(flow.values) // max(t.num_rows, 1)
        for i in range(t.num_rows):
            field = values[i * n:(i + 1) * n].reshape(d["height"][i], d["width"][i], 2)
            out[(dataset, d["split"][i], d["episode_id"][i], d["step"][i])] = field
    return out


def pooled(field, side):
    """Block means of an (H, W, 2) field down to (side, side, 2)."""
    h, w, _ = field.shape
    p = h // side
    return field.reshape(side, p, w // p, p, 2).mean(axis=(1, 3), dtype="float64").astype("float32")


def load(export, root):
    import numpy as np
    from PIL import Image
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("flowret/export", root=export)
    source = frames_index(root)
    camera = [k for k, v in ds.meta.features.items() if v["dtype"] == "image"][0]
    mismatched = {"pixels": 0, "action": 0, "state": 0}
    flows = flows_index(root) if "observation.flow" in ds.meta.features else None
    if flows is not None:
        mismatched["flow"] = 0
    for i in range(len(ds)):
        item = ds[i]
        key = (item["source.dataset"], item["source.split"], item["source.episode_id"], int(item["source.step"]))
        if key not in source:
            fail(f"frame {i}: {key} is not in the root's frames table")
        picture, action, state = source[key]
        want = np.asarray(Image.open(io.BytesIO(picture)).convert("RGB"))
        got = (item[camera].numpy().transpose(1, 2, 0) * 255.0).round().astype(np.uint8)
        mismatched["pixels"] += int(not np.array_equal(want, got))
        mismatched["action"] += int(not np.array_equal(np.asarray(action, np.float32), item["action"].numpy()))
        if "observation.state" in item:
            mismatched["state"] += int(not np.array_equal(np.asarray(state, np.float32), item["observation.state"].numpy()))
        if flows is not None:
            got_flow = item["observation.flow"].numpy()
            want_flow = pooled(flows[key], got_flow.shape[0])
            mismatched["flow"] += int(not np.allclose(want_flow, got_flow, rtol=0, atol=1e-5))
        ep = ds.meta.episodes[int(item["episode_index"])]
        if int(item["frame_index"]) != int(item["index"]) - ep["dataset_from_index"]:
            fail(f"frame {i}: frame_index {int(item['frame_index'])} against its episode's start")
        if int(item["source.step"]) != ep["flowret/from_step"] + int(item["frame_index"]):
            fail(f"frame {i}: source step {int(item['source.step'])} is not its episode's run")
    if any(mismatched.values()):
        fail(f"mismatches against the frames table: {mismatched}")
    chunk = LeRobotDataset("flowret/export", root=export, delta_timestamps={"action": [0.0, 1.0 / ds.fps]})
    item = chunk[0]
    return {
        "frames": len(ds),
        "episodes": ds.num_episodes,
        "fps": ds.fps,
        "camera": camera,
        "picture_shape": list(ds[0][camera].shape),
        "action_chunk_shape": list(item["action"].shape),
        "task": ds[0]["task"],
        "mismatched": mismatched,
    }


def main():
    export, root = sys.argv[1], sys.argv[2]
    info, episodes, files = layout(export)
    out = {"layout": {"frames": info["total_frames"], "episodes": episodes, "data_files": files,
                      "features": sorted(info["features"])}}
    if "--load" in sys.argv[3:]:
        out["lerobot"] = load(export, root)
    print(json.dumps(out))


if __name__ == "__main__":
    main()

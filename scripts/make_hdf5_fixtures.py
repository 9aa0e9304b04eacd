#!/usr/bin/env python3
"""Writes the HDF5 fixtures under data/fixtures/hdf5/ with h5py (the writer LIBERO and
robomimic use), in their datasets' layouts (formats.md §4), plus golden.json per file.

    python3 scripts/make_hdf5_fixtures.py     # needs: pip install h5py numpy

- libero/KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5: LIBERO's create_dataset.py
  layout: vlen-string attributes (problem_info, env_args, ...), integer attributes, contiguous
  (T,128,128,3) uint8 cameras stored upside down (opengl convention).
- libero_no_noops/pick_up_the_ketchup_demo.hdf5: openvla's regenerated variant: no attributes
  at all, demo numbering with gaps.
- robomimic/square_ph_image.hdf5 (contiguous) and square_ph_image_gzip.hdf5 (gzip-chunked obs
  and next_obs, as --compress writes): next_obs, mask/train and mask/valid as fixed-length
  byte strings, demo_10 after demo_2 (numeric order), 84x84 upright cameras.
- bad/: no `data` group; a demo whose actions are shorter than its images; a gzip chunk whose
  bytes were overwritten (unreadable), beside good demos.
"""
import hashlib
import json
import os

import h5py
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "data", "fixtures", "hdf5")


def picture(rng, t, cam, size):
    yy, xx = np.mgrid[0:size, 0:size]
    img = np.stack([xx * 255 // size, yy * 255 // size, np.full_like(xx, 60 * cam + 30)], -1).astype(np.uint8)
    x0 = (7 * t + 20 * cam) % (size - 10)
    img[10:20, x0:x0 + 10] = rng.integers(0, 255, 3, dtype=np.uint8)
    return img


def golden_of(path):
    """Every dataset's sha256 of its C-order bytes and shape, and its first values."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                a = obj[()]
                entry = {"shape": list(a.shape), "dtype": str(a.dtype), "sha256": hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()}
                if a.dtype.kind in "fiu":
                    entry["sum"] = float(np.asarray(a, dtype=np.float64).sum())
                    entry["first"] = np.asarray(a).reshape(-1)[:8].astype(np.float64).tolist()
                elif a.dtype.kind == "S":
                    entry["values"] = [x.decode() for x in a.reshape(-1)]
                out[name] = entry
        f.visititems(visit)
        attrs = {}
        for gname in ["data"] + [f"data/{k}" for k in f.get("data", {}).keys()]:
            if gname in f:
                for k, v in f[gname].attrs.items():
                    if isinstance(v, (bytes, str)):
                        v = v.decode() if isinstance(v, bytes) else v
                    elif isinstance(v, np.ndarray):
                        v = v.astype(np.float64).tolist()
                    else:
                        v = v.item() if hasattr(v, "item") else v
                    attrs[f"{gname}@{k}"] = v
        out["@attrs"] = attrs
    return out


def libero(path, with_attrs, demos, size):
    rng = np.random.default_rng(11)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        if with_attrs:
            data.attrs["env_name"] = "libero_kitchen_tabletop_manipulation"
            data.attrs["problem_info"] = json.dumps({"problem_name": "libero_kitchen_tabletop_manipulation", "domain_name": "robosuite",
                                                    "language_instruction": "put the black bowl on the plate"})
            data.attrs["macros_image_convention"] = "opengl"
            data.attrs["bddl_file_name"] = "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate.bddl"
            data.attrs["bddl_file_content"] = "(define (problem LIBERO_Kitchen_Tabletop_Manipulation) ...)"
            data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Kitchen_Tabletop_Manipulation", "env_kwargs": {"control_freq": 20}})
            data.attrs["num_demos"] = len(demos)
        total = 0
        for i, T in demos:
            g = data.create_group(f"demo_{i}")
            states = rng.normal(size=(T, 47))
            if with_attrs:
                g.attrs["num_samples"] = T
                g.attrs["model_file"] = f"<mujoco model='demo{i}'/>"
                g.attrs["init_state"] = states[0]
            g.create_dataset("actions", data=np.concatenate([rng.uniform(-1, 1, (T, 6)), np.sign(rng.normal(size=(T, 1)))], 1))
            g.create_dataset("states", data=states)
            g.create_dataset("robot_states", data=rng.normal(size=(T, 9)))
            g.create_dataset("rewards", data=(np.arange(T) == T - 1).astype(np.uint8))
            g.create_dataset("dones", data=(np.arange(T) == T - 1).astype(np.uint8))
            o = g.create_group("obs")
            # Upside down, as robosuite's opengl convention renders them.
            o.create_dataset("agentview_rgb", data=np.stack([picture(rng, t, 0, size)[::-1] for t in range(T)]))
            o.create_dataset("eye_in_hand_rgb", data=np.stack([picture(rng, t, 1, size)[::-1] for t in range(T)]))
            ee_pos, ee_ori = rng.normal(size=(T, 3)), rng.normal(size=(T, 3))
            o.create_dataset("gripper_states", data=rng.normal(size=(T, 2)))
            o.create_dataset("joint_states", data=rng.normal(size=(T, 7)))
            o.create_dataset("ee_states", data=np.concatenate([ee_pos, ee_ori], 1))
            o.create_dataset("ee_pos", data=ee_pos)
            o.create_dataset("ee_ori", data=ee_ori)
            total += T
        if with_attrs:
            data.attrs["total"] = total


def robomimic(path, gzip, demos=((0, 4), (2, 3), (10, 5)), bad=None):
    rng = np.random.default_rng(23)
    kw = {"compression": "gzip"} if gzip else {}
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "NutAssemblySquare", "env_version": "1.4.1", "type": 1, "env_kwargs": {"control_freq": 20}})
        total = 0
        for i, T in demos:
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = T
            g.attrs["model_file"] = f"<mujoco model='square{i}'/>"
            n_act = T - 1 if bad == "short_actions" and i == 2 else T
            g.create_dataset("actions", data=rng.uniform(-1, 1, (n_act, 7)))
            g.create_dataset("states", data=rng.normal(size=(T, 45)))
            g.create_dataset("rewards", data=(np.arange(T) == T - 1).astype(np.float64))
            g.create_dataset("dones", data=(np.arange(T) == T - 1).astype(np.int64))
            frames = {c: np.stack([picture(rng, t, k, 84) for t in range(T + 1)]) for k, c in enumerate(["agentview_image", "robot0_eye_in_hand_image"])}
            low = {"robot0_eef_pos": rng.normal(size=(T + 1, 3)), "robot0_eef_quat": rng.normal(size=(T + 1, 4)),
                   "robot0_gripper_qpos": rng.normal(size=(T + 1, 2)), "object": rng.normal(size=(T + 1, 14))}
            for grp, sl in (("obs", slice(0, T)), ("next_obs", slice(1, T + 1))):
                o = g.create_group(grp)
                for k, v in {**frames, **low}.items():
                    o.create_dataset(k, data=v[sl], **kw)
            total += T
        data.attrs["total"] = total
        m = f.create_group("mask")
        names = [f"demo_{i}" for i, _ in demos]
        m.create_dataset("train", data=np.array(names[:-1], dtype="S"))
        m.create_dataset("valid", data=np.array(names[-1:], dtype="S"))


def corrupt_a_chunk(path, dataset):
    """Overwrites the middle of one gzip chunk so it cannot be inflated."""
    with h5py.File(path, "r") as f:
        info = f[dataset].id.get_chunk_info(0)
        off, size = info.byte_offset, info.size
    with open(path, "r+b") as fh:
        fh.seek(off + size // 3)
        fh.write(b"\xff" * max(8, size // 3))


def main():
    for d in ["libero", "libero_no_noops", "robomimic", "bad"]:
        os.makedirs(os.path.join(OUT, d), exist_ok=True)
    files = {
        "libero/KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5": lambda p: libero(p, True, [(0, 4), (1, 3)], 128),
        "libero_no_noops/pick_up_the_ketchup_demo.hdf5": lambda p: libero(p, False, [(0, 3), (2, 2)], 64),
        "robomimic/square_ph_image.hdf5": lambda p: robomimic(p, False),
        "robomimic/square_ph_image_gzip.hdf5": lambda p: robomimic(p, True),
        "bad/short_actions.hdf5": lambda p: robomimic(p, True, bad="short_actions"),
        "bad/corrupt_chunk.hdf5": lambda p: (robomimic(p, True), corrupt_a_chunk(p, "data/demo_2/obs/agentview_image")),
    }
    for rel, make in files.items():
        make(os.path.join(OUT, rel))
    with h5py.File(os.path.join(OUT, "bad", "no_data_group.hdf5"), "w") as f:
        f.create_group("episodes").create_dataset("actions", data=np.zeros((2, 7)))
    golden = {}
    for rel in files:
        if rel.startswith("bad/"):
            continue
        golden[rel] = golden_of(os.path.join(OUT, rel))
    json.dump(golden, open(os.path.join(OUT, "golden.json"), "w"), indent=0)
    for rel in sorted(files) + ["bad/no_data_group.hdf5"]:
        print(rel, os.path.getsize(os.path.join(OUT, rel)))


if __name__ == "__main__":
    main()

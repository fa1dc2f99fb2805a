"""ObsBuffer: images go through shared memory and come back byte-identical, as copies."""

import copy
import multiprocessing as mp
import pickle

import numpy as np

from recoverfly.sim.obs_buffer import ObsBuffer


def _obs(seed, n=8):
    rng = np.random.default_rng(seed)
    return {"front_rgb": rng.integers(0, 256, (n, n, 3), dtype=np.uint8),
            "down_rgb": rng.integers(0, 256, (n, n, 3), dtype=np.uint8),
            "front_depth": rng.uniform(0.1, 200.0, (n, n)).astype(np.float32),
            "prompt": f"prompt {seed}", "pose": np.arange(4, dtype=np.float32)}


def test_pack_then_unpack_restores_every_image_and_keeps_the_rest_in_the_message():
    ctx = mp.get_context("spawn")
    parent = ObsBuffer(ctx, 8, [3, 4])
    worker = copy.copy(parent)  # the worker's side: the same block, its own views
    worker._views = None  # (across processes: test_vector's workers == in-process)
    step = {3: (_obs(0), 1.5, False, True, {"event": "stuck"}), 4: (_obs(1), -2.0, True, False, {})}
    sent = worker.pack("step", step)
    message = pickle.dumps(sent)
    assert len(message) < 1000  # the images stayed out of the pipe
    got = parent.unpack("step", pickle.loads(message))
    for slot, res in step.items():
        for key in ("front_rgb", "down_rgb", "front_depth", "pose"):
            assert got[slot][0][key].dtype == res[0][key].dtype
            np.testing.assert_array_equal(got[slot][0][key], res[0][key])
        assert got[slot][0]["prompt"] == res[0]["prompt"] and got[slot][1:] == res[1:]
    # the caller owns copies: the next command's images do not change them
    kept = got[3][0]["front_rgb"].copy()
    parent.unpack("reset", worker.pack("reset", {3: (_obs(7), {})}))
    np.testing.assert_array_equal(got[3][0]["front_rgb"], kept)


def test_arrays_outside_the_layout_and_other_commands_pass_through_the_message():
    ctx = mp.get_context("spawn")
    buf = ObsBuffer(ctx, 8, [0])
    odd = _obs(2)
    odd["front_rgb"] = odd["front_rgb"][:4]  # another shape: not the buffer's
    sent = buf.pack("reset", {0: (odd, {})})
    assert isinstance(sent[0][0]["front_rgb"], np.ndarray) and sent[0][0]["front_rgb"].shape == (4, 8, 3)
    np.testing.assert_array_equal(buf.unpack("reset", sent)[0][0]["front_depth"], odd["front_depth"])
    assert buf.pack("spin", {0: None}) == {0: None} and buf.unpack("busy", 0.25) == 0.25

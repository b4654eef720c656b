"""Checks, with h5py (a reader mmsim did not write), that a recording follows the ActionSense
layout: /<device>/<stream>/{data, time_s, time_str}, dtypes, shapes, rates and attributes.

usage: check_actionsense_layout.py RECORDING.hdf5
"""
import ast
import sys

import h5py
import numpy as np


def stream(f, device, name, dtype_kind, row_shape, rate=None, tol=0.05):
    g = f[device][name]
    data, t, ts = g["data"], g["time_s"], g["time_str"]
    n = data.shape[0]
    assert data.shape[1:] == row_shape, f"/{device}/{name}/data shape {data.shape}, expected (N, *{row_shape})"
    assert data.dtype.kind == dtype_kind, f"/{device}/{name}/data dtype {data.dtype}"
    assert t.shape == (n, 1) and t.dtype == np.float64, f"/{device}/{name}/time_s {t.shape} {t.dtype}"
    assert ts.shape == (n, 1) and ts.dtype == np.dtype("S26"), f"/{device}/{name}/time_str {ts.shape} {ts.dtype}"
    tv = t[:, 0]
    assert np.all(np.diff(tv) >= 0), f"/{device}/{name}/time_s is not sorted"
    assert tv[0] > 1e9, "time_s is seconds since the epoch"
    first = ts[0, 0].decode()
    assert len(first) == 26 and first[4] == "-" and first[10] == " " and first[19] == ".", first
    if rate is not None:
        measured = (n - 1) / (tv[-1] - tv[0])
        assert abs(measured - rate) / rate < tol, f"/{device}/{name} rate {measured:.2f} Hz, expected {rate}"
    assert "SensorStreamer class name" in f[device].attrs, f"/{device} has no 'SensorStreamer class name'"
    return g


def main(path):
    with h5py.File(path, "r") as f:
        for side in ("left", "right"):
            g = stream(f, f"myo-{side}", "emg", "i", (8,), rate=200)
            assert g["time_s_original"].shape == g["time_s"].shape
            headings = ast.literal_eval(g.attrs["Data headings"])
            assert len(headings) == 8, headings
            stream(f, f"tactile-glove-{side}", "tactile_data", "f", (32, 32), rate=30, tol=0.1)
            assert f[f"tactile-glove-{side}"]["tactile_data"]["data"].dtype == np.float32
        seg = stream(f, "xsens-segments", "position_cm", "f", (63, 3), rate=60)
        assert seg["data"].dtype == np.float64
        assert len(ast.literal_eval(seg.attrs["Data headings"])) == 63
        assert seg["xsens_sample_number"].shape == (seg["data"].shape[0], 1)
        stream(f, "xsens-CoM", "position_cm", "f", (3,), rate=60)
        gaze = stream(f, "eye-tracking-gaze", "position", "f", (2,))
        assert np.all((gaze["data"][:] >= 0) & (gaze["data"][:] <= 1)), "gaze is normalised to [0, 1]"
        video = stream(f, "eye-tracking-video-world", "frame_timestamp", "f", (1,), rate=30)
        assert np.allclose(video["data"][:, 0], video["time_s"][:, 0])
        acts = f["experiment-activities"]["activities"]
        assert acts["data"].dtype == np.dtype("S500") and acts["data"].shape[1] == 4
        rows = [[c.decode() for c in r] for r in acts["data"][:]]
        starts = sum(1 for r in rows if r[1] == "Start")
        stops = sum(1 for r in rows if r[1] == "Stop")
        assert starts == stops > 0, (starts, stops)
        assert all(r[2] in ("Good", "Maybe", "Bad", "") for r in rows)
        assert "SensorStreamer class name" in f["experiment-activities"].attrs
    print("ok")


if __name__ == "__main__":
    main(sys.argv[1])

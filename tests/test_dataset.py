"""prepare, subject-wise splits and the window / cycle Datasets."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from gaitdrake.data import dataset as D
from gaitdrake.errors import DataError
from gaitdrake.body.skeleton import MARKERS

from test_cycles import analytic_trial


def _trials():
    out = []
    for k, f in enumerate([0.8, 0.9, 1.0, 1.1]):
        t, _ = analytic_trial(f_stride=f, seed=k, noise=0.0005)
        out.append(replace(t, subject=f"s{k}", source=f"s{k}.c3d"))
    return out


def test_prepare_resamples_reorders_and_masks_missing_markers():
    t = _trials()[0]
    # drop C7 and shuffle the marker order: prepare must restore MARKERS order
    keep = [i for i, n in enumerate(t.marker_names) if n != "C7"][::-1]
    t = replace(t, marker_names=tuple(t.marker_names[i] for i in keep), p_WM=t.p_WM[:, keep],
                mask=t.mask[:, keep])
    t.mask[100:104, 0] = False
    t.p_WM[100:104, 0] = np.nan
    (p,) = D.prepare([t], dt=0.005)
    assert p.x.shape == (2 * (t.num_frames - 1) + 1, 20, 3) and p.dt == 0.005
    assert not p.mask[:, MARKERS.index("C7")].any()
    assert any("C7" in n for n in p.trial.notes) and any("interpolated 1 gap" in n for n in p.trial.notes)
    j = MARKERS.index("LASI")
    i = t.marker_names.index("LASI")
    assert np.allclose(p.x[::2, j], t.p_WM[:, i], atol=1e-12)
    assert abs(p.mean_cadence() - 96.0) < 0.96
    # velocity of the pelvis marker is the walking speed
    assert abs(np.nanmedian(p.xdot[:, j, 0]) - 1.2) < 0.01


def test_split_by_subject_is_disjoint_deterministic_and_nonempty():
    items = [type("I", (), {"subject": f"s{k % 5}"})() for k in range(17)]
    a = D.split_by_subject(items, seed=4)
    b = D.split_by_subject(items, seed=4)
    assert [[id(x) for x in s] for s in a] == [[id(x) for x in s] for s in b]
    subj = [set(x.subject for x in s) for s in a]
    assert all(subj) and not (subj[0] & subj[1] or subj[0] & subj[2] or subj[1] & subj[2])
    assert sum(len(s) for s in a) == 17
    three = D.split_by_subject(items[:3], seed=0)
    assert all(len(s) == 1 for s in three)
    with pytest.raises(DataError, match="item #0"):
        D.split_by_subject([type("I", (), {"subject": ""})()])


def test_window_dataset_items():
    prep = D.prepare(_trials(), dt=0.01)
    ds = D.WindowDataset(prep, length=120, stride=60)
    n_expected = sum((p.num_frames - 120) // 60 + 1 for p in prep)
    assert len(ds) == n_expected and ds.skipped == 0
    it = ds[3]
    assert it["x"].shape == (120, 20, 3) and it["x"].dtype == torch.float64
    assert it["mask"].dtype == torch.bool and it["mask"].shape == (120, 20)
    assert not torch.isnan(it["x"]).any() and not torch.isnan(it["xdot"]).any()
    assert (it["x"][~it["mask"]] == 0).all()
    k = it["trial"]
    assert abs(float(it["cadence"]) - prep[k].mean_cadence()) < 1.0
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["x"].shape == (4, 120, 20, 3) and len(batch["subject"]) == 4


def test_cycle_dataset_resample_and_pad():
    prep = D.prepare(_trials(), dt=0.01)
    ds = D.CycleDataset(prep, steps=50)
    assert len(ds) == sum(len(p.cycles) for p in prep)
    it = ds[0]
    assert it["x"].shape == (50, 20, 3)
    # strike to strike: the heel relative to the pelvis is at its maximum at both ends
    j = MARKERS.index("RHEE" if it["side"] == "r" else "LHEE")
    rel = it["x"][:, j, 0] - it["x"][:, MARKERS.index("LASI"), 0]
    assert abs(float(rel[0] - rel[-1])) < 0.01
    padded = D.CycleDataset(prep, steps=None, mode="pad")
    lengths = [int(padded[i]["mask"].any(dim=1).sum()) for i in range(len(padded))]
    assert max(lengths) == padded.steps
    assert not padded[int(np.argmin(lengths))]["mask"][-1].any()
    with pytest.raises(DataError, match="frames > steps=10"):
        D.CycleDataset(prep, steps=10, mode="pad")

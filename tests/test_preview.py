"""The side preview (torch_flatten.preview) against a phantom whose fetal side faces +x."""
from __future__ import annotations

import os

import numpy as np
import pytest

from torch_flatten import preview as PV
from torch_flatten.mesh import boundary_faces
from torch_flatten.phantoms import make_phantom, phantom_mesh
from torch_flatten.template import FETAL, MATERNAL, RIM

# Object z (the fetal normal of the flat phantom) -> world +x; a proper rotation.
TO_PLUS_X = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


@pytest.fixture(scope="module")
def scene():
    """A small bowl (12 x 9 cm) posed with its fetal side towards +x, 3 mm voxels."""
    ph = make_phantom("bowl", seed=0, scale=0.6, rotation=tuple(TO_PLUS_X.ravel()),
                      translation=(0.0, 0.0, 0.0))
    raster = ph.rasterize()
    verts, tets, truth = phantom_mesh(ph, spacing=6.0)
    return {"raster": raster, "image": ph.image(raster), "verts": verts,
            "faces": boundary_faces(tets), "labels": truth["labels"]}


def _args(scene, image="image"):
    r = scene["raster"]
    return (scene[image] if image else None, r["mask"], r["affine"], scene["verts"],
            scene["faces"], scene["labels"])


def _render(tmp_path, scene, name, image="image", **kw):
    import matplotlib.image as mpimg
    path = tmp_path / name
    PV.write_side_preview(path, *_args(scene, image), **kw)
    return mpimg.imread(path)[..., :3]


def _colour_pixels(png, lab, tol=0.02):
    """(P, 2) (row, column) of the pixels drawn in a label's colour."""
    return np.argwhere((np.abs(png - np.asarray(PV.SIDE_COLOURS[lab])) < tol).all(-1))


@pytest.fixture(scope="module")
def plain(tmp_path_factory, scene):
    tmp = tmp_path_factory.mktemp("preview")
    return tmp, _render(tmp, scene, "plain.png")


def test_nearest_side_agrees_with_the_phantom_truth(scene):
    """The analytic side of every mask-surface voxel (Phantom.rasterize) against the label
    of the nearest mesh vertex: measured 95.7 % agreement (the misses are corners where
    rim and sides meet within a voxel)."""
    side = scene["raster"]["side"]
    ijk = np.argwhere((side >= FETAL) & (side <= RIM))
    got = PV.nearest_side(ijk, scene["raster"]["affine"], scene["verts"], scene["faces"],
                          scene["labels"])
    want = side[tuple(ijk.T)]
    assert (got == want).mean() > 0.9
    for lab in (FETAL, MATERNAL):
        assert (got[want == lab] == lab).mean() > 0.9


def test_slices_put_fetal_on_plus_x(scene):
    r = scene["raster"]
    slices = PV.side_slices(scene["image"], r["mask"].astype(bool), r["affine"],
                            scene["verts"], scene["faces"], scene["labels"])
    centre = np.round(np.argwhere(r["mask"]).mean(0)).astype(int)
    assert [s["index"] for s in slices] == centre.tolist()
    # Across axes 1 and 2 the horizontal axis is voxel axis 0 = world +x here.
    for s in slices[1:]:
        assert s["axes"][0] == 0
        cols = {lab: np.argwhere(s["overlay"] == lab)[:, 1] for lab in (FETAL, MATERNAL)}
        assert len(cols[FETAL]) and len(cols[MATERNAL])
        assert cols[FETAL].mean() > cols[MATERNAL].mean() + 1.0
        # Outline only: every coloured pixel is inside the mask.
        assert s["mask"][s["overlay"] > 0].all()


@pytest.mark.slow   # matplotlib page renders: 2-13 s each on a shared core
def test_png_size_and_fetal_colour_on_the_right(plain):
    tmp, png = plain
    w, h = (int(round(x * PV.DPI)) for x in PV.FIGSIZE)
    assert png.shape == (h, w, 3)
    assert os.listdir(tmp) == ["plain.png"]          # written atomically, no leftovers
    for k in (1, 2):                                 # panels whose horizontal axis is x
        x0, _, wx, _ = PV._PANELS[k]
        cols = {}
        for lab in (FETAL, MATERNAL):
            px = _colour_pixels(png, lab)
            px = px[(px[:, 1] >= x0 * w) & (px[:, 1] < (x0 + wx) * w)]
            # The legend's patches lie above the panels; keep the panel's rows only.
            px = px[px[:, 0] > 0.2 * h]
            assert len(px) > 20
            cols[lab] = px[:, 1].mean()
        assert cols[FETAL] > cols[MATERNAL]
    assert len(_colour_pixels(png, RIM)) > 0


@pytest.mark.slow   # matplotlib page renders: 2-13 s each on a shared core
def test_stamp_changes_the_picture(tmp_path, scene, plain):
    stamped = _render(tmp_path, scene, "stamped.png", stamp="SUSPECT")
    assert stamped.shape == plain[1].shape
    changed = (np.abs(stamped - plain[1]) > 0.05).any(-1).mean()
    assert changed > 0.02                            # large letters across the page


@pytest.mark.slow   # matplotlib page renders: 2-13 s each on a shared core
def test_without_image_the_mask_is_grey(tmp_path, scene, plain):
    png = _render(tmp_path, scene, "mask.png", image=None)
    assert png.shape == plain[1].shape
    grey = (np.abs(png - 0.5) < 0.02).all(-1)        # the mask at mid grey
    assert grey.sum() > 1000
    assert len(_colour_pixels(png, FETAL)) > 20


@pytest.mark.slow   # matplotlib page renders: 2-13 s each on a shared core
def test_a_4d_image_shows_its_first_frame(tmp_path, scene, plain):
    first = scene["image"]
    four = np.stack([first, first[::-1] * 3.0], -1)
    png = _render(tmp_path, {**scene, "image4": four}, "four.png", image="image4")
    np.testing.assert_array_equal(png, plain[1])

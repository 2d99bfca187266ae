"""Real data (slow): Strecha's fountain-P11 and Herz-Jesus-P8 as frame folders, ours beside pycolmap."""
from __future__ import annotations

import pytest


@pytest.mark.slow
@pytest.mark.parametrize("name", ["fountain-P11", "Herz-Jesus-P8"])
def test_camera_centres_beside_pycolmap(shared_data, name):
    from crossview.ground.strecha import compare

    folder = shared_data / "strecha" / name
    if not folder.is_dir():
        pytest.skip(f"{name} not present")
    out = compare(folder)                   # no focal given: the stage finds it
    print(out)
    assert out["ours"]["registered"] == out["images"]
    assert out["ours"]["rmse_m"] <= 1.5 * out["pycolmap"]["rmse_m"]

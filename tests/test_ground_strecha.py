"""Real data (slow): Strecha's fountain-P11 as a frame folder, ours beside pycolmap."""
from __future__ import annotations

import pytest


@pytest.mark.slow
def test_fountain_camera_centres(shared_data):
    from crossview.ground.strecha import compare

    folder = shared_data / "strecha" / "fountain-P11"
    if not folder.is_dir():
        pytest.skip("fountain-P11 not present")
    out = compare(folder, focal=1380.0 * 0.9)
    print(out)
    assert out["ours"]["registered"] >= 3
    assert out["ours"]["rmse_m"] <= max(1.5 * out["pycolmap"]["rmse_m"], 0.05)

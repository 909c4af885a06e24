"""benchmarks/studio.py's pixel test of a painted scene: the studio's own screenshot is drawn,
an empty viser view and a view without the hand are not."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from tests.helpers.scripts import load_benchmark
from tests.helpers.server import REPO

drawn = load_benchmark("studio").drawn


def png(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array.astype(np.uint8)).save(buffer, "PNG")
    return buffer.getvalue()


def test_a_painted_scene_is_told_from_an_empty_or_half_drawn_one():
    shot = np.asarray(Image.open(REPO / "docs" / "images" / "studio.png").convert("RGB"))
    assert drawn(png(shot))
    assert not drawn(png(np.full((300, 400, 3), (38, 38, 46))))  # viser's empty view
    table_only = np.full((300, 400, 3), (38, 38, 46))
    table_only[100:250, 80:320] = (200, 203, 208)  # the table top, no hand yet
    assert not drawn(png(table_only))
    table_only[150:170, 150:180] = (214, 170, 120)  # the hand appears
    assert drawn(png(table_only))

"""The pipeline bench's input (bench/pipeline.py): a segment encoded once, its packets repeated."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from annotator.media.video import open_source
from annotator.media.videowrite import write_h264

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_pipeline", ROOT / "bench" / "pipeline.py")
bench_pipeline = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = bench_pipeline
_spec.loader.exec_module(bench_pipeline)


def test_the_segment_is_the_largest_divisor_in_range_or_the_whole() -> None:
    assert bench_pipeline.segment_length(36_924) == 3077  # 12 copies
    assert bench_pipeline.segment_length(9000) == 3000
    assert bench_pipeline.segment_length(1009) == 1009  # prime: no loop
    assert bench_pipeline.segment_length(500) == 500  # shorter than a segment


def test_a_looped_copy_decodes_to_the_segment_over_and_over(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = [np.full((64, 96, 3), 8 * k, np.uint8) + rng.integers(0, 4, (64, 96, 3), dtype=np.uint8) for k in range(30)]
    segment = tmp_path / "segment.mp4"
    write_h264(segment, frames, 30, gop=10, preset="superfast", crf=18)
    out = tmp_path / "looped.mp4"
    assert bench_pipeline.looped_copy(segment, out, 3) == 90
    got = np.stack(list(open_source(out)))
    once = np.stack(list(open_source(segment)))
    assert got.shape[0] == 90
    for r in range(3):
        assert np.array_equal(got[30 * r: 30 * (r + 1)], once)


def test_the_flop_count_of_one_frame_is_torchs_two_per_multiply_add() -> None:
    import torch

    conv = torch.nn.Conv2d(3, 4, 3, padding=1, bias=False)  # 4 x 3 x 9 MACs at each of 8 x 8 pixels
    assert bench_pipeline.encoder_flops(conv, 8) == 2 * 4 * 3 * 9 * 8 * 8

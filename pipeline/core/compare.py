"""`ibr compare`: several methods on one capture, one metrics table, one side-by-side video."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from ..io.video import Mp4Writer, read_frames


def metrics_markdown(rows: list[dict]) -> str:
    """rows: {"method", "heldout": {...} | None, "novel": {...} | None, "seconds"}, seconds
    the wall time of the method's run in the comparison (the first one's includes the stages
    the later ones find cached; the report page's "stage seconds" sums the method's stages)."""
    lines = ["| method | held-out PSNR | held-out SSIM | novel PSNR | novel SSIM | run seconds |", "|---|---|---|---|---|---|"]
    for r in rows:
        h, n = r.get("heldout") or {}, r.get("novel") or {}
        fmt = lambda d, k, f: (f % d[k]) if k in d else "-"  # noqa: E731
        lines.append(
            f"| {r['method']} | {fmt(h, 'psnr', '%.2f')} | {fmt(h, 'ssim', '%.4f')} | {fmt(n, 'psnr', '%.2f')} | {fmt(n, 'ssim', '%.4f')} | {r['seconds']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def _label(frame: np.ndarray, text: str) -> np.ndarray:
    out = frame.copy()
    scale = max(0.4, frame.shape[0] / 600)
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(out, (0, 0), (tw + 12, th + base + 10), (0, 0, 0), -1)
    cv2.putText(out, text, (6, th + 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def side_by_side(videos: list[tuple[str, Path]], out_path: Path, fps: float) -> int:
    """Tile the videos left to right with their labels, frame by frame (streaming).
    Returns the frame count (the shortest input's)."""
    if not videos:
        raise InputError("compare: no videos to tile")
    readers, sizes = [], []
    for _, path in videos:
        meta, frames = read_frames(path)
        readers.append(frames)
        sizes.append(meta["size"])
    h = min(s[1] for s in sizes) // 2 * 2
    widths = [int(round(s[0] * h / s[1])) // 2 * 2 for s in sizes]
    n = 0
    with Mp4Writer(out_path, sum(widths), h, fps) as writer:
        while True:
            tiles = []
            for (label, _), r, (w0, h0), w in zip(videos, readers, sizes, widths):
                try:
                    frame = next(r)
                except StopIteration:
                    return n
                if (w0, h0) != (w, h):
                    frame = cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
                tiles.append(_label(frame, label))
            writer.write(np.concatenate(tiles, axis=1))
            n += 1


def write_table(out_dir: Path, rows: list[dict]) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / "compare.md"
    md.write_text(metrics_markdown(rows))
    js = out_dir / "compare.json"
    js.write_text(json.dumps(rows, indent=1))
    return md, js

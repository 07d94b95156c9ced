"""Which photos to match when there are too many to match every pair: image retrieval with
a vocabulary built from the capture itself.

Each photo's SIFT descriptors (already in the matching database) are quantized against a
two-level vocabulary (k-means of a sample of the capture's descriptors: COARSE_WORDS
words, each split into FINE_WORDS), counted into a histogram weighted by inverse document
frequency, square-rooted and normalized; the cosine similarity of two histograms ranks
the candidate pairs. Each photo is paired with its `neighbors` most similar ones.

Whether the photos are in capture order is read from the same similarities: when most
photos next to each other by name are among each other's nearest neighbours, the names
follow a path (a video, a walk), sequential matching applies, and retrieval adds only the
loop closures (similar photos far apart in the sequence).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COARSE_WORDS, FINE_WORDS = 64, 16
SAMPLE_PER_IMAGE = 150
MAX_SAMPLE = 60_000
ORDERED_SHARE = 0.6  # of consecutive photos that must be retrieval neighbours
ORDER_NEIGHBORS = 5  # ... among each other's this many most similar
LOOP_NEIGHBORS = 3  # loop-closure candidates per photo of an ordered capture


def _kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = 12) -> np.ndarray:
    """(k, D) centres of (N, D) float32 points: k-means++ seeding, Lloyd iterations."""
    k = min(k, len(x))
    centres = [x[rng.integers(len(x))]]
    d2 = np.sum((x - centres[0]) ** 2, axis=1)
    for _ in range(1, k):
        i = rng.choice(len(x), p=d2 / d2.sum()) if d2.sum() > 0 else rng.integers(len(x))
        centres.append(x[i])
        d2 = np.minimum(d2, np.sum((x - x[i]) ** 2, axis=1))
    c = np.array(centres, np.float32)
    for _ in range(iters):
        lab = _nearest(x, c)
        for j in range(k):
            sel = lab == j
            if sel.any():
                c[j] = x[sel].mean(axis=0)
    return c


def _nearest(x: np.ndarray, c: np.ndarray, chunk: int = 20_000) -> np.ndarray:
    """Index of the nearest centre of each row of x (squared Euclidean, chunked)."""
    cc = np.sum(c * c, axis=1)
    out = np.empty(len(x), np.int64)
    for s in range(0, len(x), chunk):
        xs = x[s : s + chunk]
        out[s : s + chunk] = np.argmin(cc[None] - 2.0 * xs @ c.T, axis=1)
    return out


class Vocabulary:
    """A two-level vocabulary of SIFT descriptors (COARSE_WORDS x FINE_WORDS words)."""

    def __init__(self, sample: np.ndarray, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.coarse = _kmeans(sample, COARSE_WORDS, rng)
        lab = _nearest(sample, self.coarse)
        self.fine = []
        for j in range(len(self.coarse)):
            pts = sample[lab == j]
            self.fine.append(_kmeans(pts, FINE_WORDS, rng, iters=8) if len(pts) else self.coarse[j : j + 1])
        self.size = len(self.coarse) * FINE_WORDS

    def words(self, desc: np.ndarray) -> np.ndarray:
        top = _nearest(desc, self.coarse)
        out = np.empty(len(desc), np.int64)
        for j in np.unique(top):
            sel = top == j
            out[sel] = j * FINE_WORDS + _nearest(desc[sel], self.fine[j])
        return out


def similarities(descriptors: list[np.ndarray], seed: int = 0) -> np.ndarray:
    """(N, N) cosine similarity of the photos' visual-word histograms; descriptors: one
    (n_i, 128) array per photo."""
    rng = np.random.default_rng(seed)
    per = max(1, min(SAMPLE_PER_IMAGE, MAX_SAMPLE // max(1, len(descriptors))))
    sample = np.concatenate([d[rng.choice(len(d), min(per, len(d)), replace=False)] for d in descriptors if len(d)]).astype(np.float32)
    vocab = Vocabulary(sample, seed)
    hist = np.zeros((len(descriptors), vocab.size), np.float32)
    for i, d in enumerate(descriptors):
        if len(d):
            hist[i] = np.bincount(vocab.words(d.astype(np.float32)), minlength=vocab.size)
    df = np.count_nonzero(hist, axis=0)
    idf = np.log((len(descriptors) + 1) / (df + 1)).astype(np.float32)
    h = np.sqrt(hist) * idf
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    return h @ h.T


def nearest(sim: np.ndarray, k: int) -> list[list[int]]:
    """Each photo's k most similar others, most similar first."""
    s = sim.copy()
    np.fill_diagonal(s, -np.inf)
    k = min(k, len(s) - 1)
    return [list(np.argsort(-row)[:k]) for row in s]


def is_ordered(sim: np.ndarray) -> bool:
    """Whether photos next to each other in name order are mostly among each other's
    ORDER_NEIGHBORS most similar (by chance about ORDER_NEIGHBORS / N of them would be)."""
    if len(sim) < 3 * ORDER_NEIGHBORS:
        return False
    nn = nearest(sim, ORDER_NEIGHBORS)
    hits = sum(1 for i in range(len(sim) - 1) if i + 1 in nn[i] or i in nn[i + 1])
    return hits >= ORDERED_SHARE * (len(sim) - 1)


def retrieval_pairs(sim: np.ndarray, k: int) -> set[tuple[int, int]]:
    """Each photo with its k most similar others, as (i, j) with i < j."""
    return {(min(i, j), max(i, j)) for i, row in enumerate(nearest(sim, k)) for j in row}


def loop_pairs(sim: np.ndarray, min_gap: int) -> set[tuple[int, int]]:
    """Each photo with its LOOP_NEIGHBORS most similar others at least min_gap apart in
    the sequence (where a path comes back to a place it has been)."""
    s = sim.copy()
    n = len(s)
    idx = np.arange(n)
    s[np.abs(idx[:, None] - idx[None]) < min_gap] = -np.inf
    out = set()
    for i in range(n):
        for j in np.argsort(-s[i])[:LOOP_NEIGHBORS]:
            if np.isfinite(s[i, j]):
                out.add((min(i, int(j)), max(i, int(j))))
    return out


def database_descriptors(db_path: Path, names: list[str]) -> list[np.ndarray]:
    """The SIFT descriptors of each named photo from a COLMAP database, in that order."""
    import pycolmap

    db = pycolmap.Database.open(str(db_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        return [np.asarray(db.read_descriptors(ids[n]).data) for n in names]
    finally:
        db.close()


def write_pairs(path: Path, names: list[str], pairs: set[tuple[int, int]]) -> int:
    """A COLMAP image-pair list ("name1 name2" per line); returns the number of pairs."""
    path.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in sorted(pairs)))
    return len(pairs)

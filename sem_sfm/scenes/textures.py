"""Procedural (and optional photo) textures with mip-maps, and filtered texture lookup.

Every texture is a periodic RGB image ``(T, T, 3)`` float32 in [0, 1] with ``T`` a power of two,
stored with its full mip pyramid (2x2 box filter down to 1x1). Lookups are trilinear (bilinear in
the two nearest mip levels, blended) with wrap-around addressing, so minified surfaces are not
aliased and a texture repeats seamlessly.

Texture coordinates ``uv`` are in texture periods (``uv = (0.5, 0.5)`` is the middle of the first
tile); ``lod`` is the mip level (0 = full resolution, ``lod = log2(texels per pixel)``).

Kinds made in code (``KINDS``):

- ``noise``: multi-octave (1/f) colour noise, rich in detail at every scale (well textured).
- ``leaves``: "dead leaves": overlapping discs, boxes and triangles of power-law sizes and random
  colours over noise; edges and corners at every scale, like natural images (the most distinctive).
- ``blobs``: thresholded low-frequency noise patches over fine noise (camouflage / stone).
- ``bricks``: running-bond bricks with mortar and per-brick colour variation (repetitive).
- ``tiles``: square tiles with grout, colours from a 1-3 colour palette (strongly repetitive).
- ``windows``: a facade with a regular grid of identical windows (strongly repetitive).
- ``checker``: a checkerboard (strongly repetitive, no other detail).
- ``plain``: almost uniform paint with faint low-frequency variation (low texture).
- ``planks``: wooden planks (anisotropic grain, repetitive boards).
- ``photo``: a crop of a photo from a user-given folder (training only; never committed).
"""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import numpy as np

KINDS = ("noise", "leaves", "blobs", "bricks", "tiles", "windows", "checker", "plain", "planks")


class Texture:
    """A periodic RGB texture with its mip pyramid.

    ``levels[k]`` is ``(T / 2**k, T / 2**k, 3)`` float32; ``levels[-1]`` is ``(1, 1, 3)``.
    """

    def __init__(self, image: np.ndarray, name: str = ""):
        image = np.ascontiguousarray(image, dtype=np.float32)
        h, w = image.shape[:2]
        if h != w or h & (h - 1):
            raise ValueError(f"texture {name!r} must be square with a power-of-two side, got {image.shape}")
        self.name = name
        self.levels = [image]
        while self.levels[-1].shape[0] > 1:
            a = self.levels[-1]
            self.levels.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))

    @property
    def size(self) -> int:
        return self.levels[0].shape[0]

    def sample(self, uv: np.ndarray, lod: np.ndarray) -> np.ndarray:
        """Trilinear, wrap-around lookup.

        Args:
            uv: ``(N, 2)`` texture coordinates in periods (x to the right, y down the image).
            lod: ``(N,)`` mip level, clamped to ``[0, len(levels) - 1]``.
        Returns:
            ``(N, 3)`` float32 colours.
        """
        n = uv.shape[0]
        out = np.empty((n, 3), np.float32)
        if n == 0:
            return out
        top = len(self.levels) - 1
        lod = np.clip(lod, 0.0, float(top))
        base = np.minimum(np.floor(lod).astype(np.int32), top)
        frac = (lod - base).astype(np.float32)
        for lv in np.unique(base):
            idx = np.nonzero(base == lv)[0]
            c0 = self._bilinear(int(lv), uv[idx])
            if lv < top:
                f = frac[idx, None]
                c1 = self._bilinear(int(lv) + 1, uv[idx])
                c0 = c0 * (1.0 - f) + c1 * f
            out[idx] = c0
        return out

    def _bilinear(self, level: int, uv: np.ndarray) -> np.ndarray:
        """Bilinear lookup with wrap-around (OpenCV remap: weights quantised to 1/32 texel)."""
        import cv2

        img = self.levels[level]
        size = img.shape[0]
        n = uv.shape[0]
        cols = 1024
        rows = -(-n // cols)
        maps = np.zeros((2, rows * cols), np.float32)  # remap wants 2-D maps under 32767 wide
        maps[0, :n] = np.mod(uv[:, 0] * size - 0.5, size)
        maps[1, :n] = np.mod(uv[:, 1] * size - 0.5, size)
        out = cv2.remap(img, maps[0].reshape(rows, cols), maps[1].reshape(rows, cols), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_WRAP)
        return out.reshape(-1, 3)[:n]


# ----------------------------------------------------------------------------- generators


def _fbm(rng: np.random.Generator, n: int, beta: float = 2.0, fmin: float = 1.0, fmax: float | None = None) -> np.ndarray:
    """Periodic noise with a 1/f^(beta/2) amplitude spectrum, zero mean, unit std, ``(n, n)`` float32."""
    white = rng.standard_normal((n, n))
    spec = np.fft.rfft2(white)
    fy = np.fft.fftfreq(n)[:, None] * n
    fx = np.fft.rfftfreq(n)[None, :] * n
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    amp = f ** (-beta / 2.0)
    amp[f < fmin] = 0.0
    if fmax is not None:
        amp[f > fmax] = 0.0
    amp[0, 0] = 0.0
    out = np.fft.irfft2(spec * amp, s=(n, n))
    out -= out.mean()
    out /= out.std() + 1e-12
    return out.astype(np.float32)


def _random_color(rng: np.random.Generator, lo: float = 0.1, hi: float = 0.9) -> np.ndarray:
    return rng.uniform(lo, hi, 3).astype(np.float32)


def _palette_map(t: np.ndarray, colors: np.ndarray) -> np.ndarray:
    """Map ``t`` in [0, 1] ``(H, W)`` through a piecewise-linear palette ``(P, 3)`` -> ``(H, W, 3)``."""
    p = len(colors) - 1
    x = np.clip(t, 0, 1) * p
    i = np.minimum(np.floor(x).astype(np.int32), p - 1)
    f = (x - i)[..., None]
    return (colors[i] * (1 - f) + colors[i + 1] * f).astype(np.float32)


def _squash(x: np.ndarray, gain: float = 1.0) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-gain * x))


def tex_noise(rng: np.random.Generator, n: int) -> np.ndarray:
    beta = rng.uniform(1.2, 2.0)
    a = _fbm(rng, n, beta=beta)
    b = _fbm(rng, n, beta=beta + 0.5)
    colors = np.stack([_random_color(rng, 0.05, 0.95) for _ in range(rng.integers(3, 6))])
    img = _palette_map(_squash(a, 1.3), colors)
    img *= (1.0 + 0.25 * np.tanh(b))[..., None]
    return np.clip(img, 0, 1)


def tex_leaves(rng: np.random.Generator, n: int) -> np.ndarray:
    import cv2

    img = tex_noise(rng, n) * np.float32(0.6) + np.float32(0.2)
    img = np.ascontiguousarray(img)
    rmin, rmax = n / 120.0, n / 5.0
    count = int(rng.integers(400, 900))  # the same look at any resolution (sizes scale with n)
    # radii with density ~ r^-3 (scale invariant), largest first so small ones stay visible
    u = rng.random(count)
    r = 1.0 / np.sqrt(u / rmin**2 + (1 - u) / rmax**2)
    r = np.sort(r)[::-1]
    palette = rng.uniform(0.0, 1.0, (int(rng.integers(4, 9)), 3))
    shift = 4  # sub-pixel precision bits for cv2 drawing
    for ri in r:
        cx, cy = rng.uniform(0, n, 2)
        col = palette[int(rng.integers(0, len(palette)))] * rng.uniform(0.6, 1.1)
        col = tuple(float(c) for c in np.clip(col + rng.normal(0, 0.05, 3), 0, 1))
        shape = rng.integers(0, 3)
        ang = rng.uniform(0, 2 * np.pi)
        if shape == 0:
            pts = None
        elif shape == 1:
            a = ang + np.array([0, 0.5, 1.0, 1.5]) * np.pi
            asp = rng.uniform(0.4, 1.0)
            pts = np.stack([np.cos(a) * ri, np.sin(a) * ri * asp], 1)
            c, s_ = np.cos(ang), np.sin(ang)
            pts = pts @ np.array([[c, s_], [-s_, c]])
        else:
            a = ang + np.sort(rng.uniform(0, 2 * np.pi, 3))
            pts = np.stack([np.cos(a) * ri, np.sin(a) * ri], 1)
        for ox in (-n, 0, n):
            for oy in (-n, 0, n):
                x, y = cx + ox, cy + oy
                if x + ri < 0 or x - ri > n or y + ri < 0 or y - ri > n:
                    continue
                if pts is None:
                    cv2.circle(img, (int(x * 16), int(y * 16)), int(ri * 16), col, -1, cv2.LINE_AA, shift)
                else:
                    q = np.round((pts + [x, y]) * 16).astype(np.int32)
                    cv2.fillPoly(img, [q], col, cv2.LINE_AA, shift)
    fine = _fbm(rng, n, beta=1.5, fmin=n / 32)
    return np.clip(img * (1.0 + 0.05 * fine)[..., None], 0, 1).astype(np.float32)


def tex_blobs(rng: np.random.Generator, n: int) -> np.ndarray:
    low = _fbm(rng, n, beta=3.0, fmin=1.0)
    fine = _fbm(rng, n, beta=1.0, fmin=n / 16)
    k = int(rng.integers(2, 4))
    thresholds = np.quantile(low, np.linspace(0, 1, k + 1)[1:-1])
    label = np.digitize(low, thresholds)
    colors = np.stack([_random_color(rng) for _ in range(k)])
    img = colors[label] * (1.0 + 0.12 * fine)[..., None]
    return np.clip(img, 0, 1).astype(np.float32)


def tex_bricks(rng: np.random.Generator, n: int) -> np.ndarray:
    cols = int(rng.choice([4, 8]))
    rows = cols * 2 if rng.random() < 0.7 else cols * 4
    bw, bh = n // cols, n // rows
    mortar = max(1, int(round(rng.uniform(0.06, 0.12) * bh)))
    y, x = np.mgrid[0:n, 0:n]
    row = y // bh
    xs = (x + (row % 2) * (bw // 2)) % n
    col = xs // bw
    in_mortar = ((y % bh) < mortar) | ((xs % bw) < mortar)
    base = _random_color(rng, 0.25, 0.75)
    var = rng.uniform(0.05, 0.25)
    brick_ids = (row * cols + col) % (rows * cols)
    brick_col = base[None] * (1.0 + var * rng.standard_normal((rows * cols, 1))).astype(np.float32)
    img = brick_col[brick_ids]
    fine = _fbm(rng, n, beta=1.2, fmin=n / 32)
    img = img * (1.0 + 0.08 * fine)[..., None]
    mortar_col = _random_color(rng, 0.6, 0.85) * np.float32(rng.uniform(0.8, 1.0))
    img[in_mortar] = mortar_col * (1.0 + 0.05 * fine[in_mortar])[:, None]
    return np.clip(img, 0, 1).astype(np.float32)


def tex_tiles(rng: np.random.Generator, n: int) -> np.ndarray:
    k = int(rng.choice([4, 8, 16]))
    ts = n // k
    grout = max(1, int(round(rng.uniform(0.03, 0.08) * ts)))
    y, x = np.mgrid[0:n, 0:n]
    tid = (y // ts) * k + (x // ts)
    in_grout = ((y % ts) < grout) | ((x % ts) < grout)
    npal = int(rng.integers(1, 4))
    pal = np.stack([_random_color(rng) for _ in range(npal)])
    if npal == 2 and rng.random() < 0.5:  # checkered tiles
        choice = ((y // ts) + (x // ts)) % 2
    else:
        choice = rng.integers(0, npal, k * k)[tid]
    img = pal[choice]
    img = img * (1.0 + 0.03 * _fbm(rng, n, beta=1.5, fmin=n / 16))[..., None]
    img[in_grout] = _random_color(rng, 0.3, 0.8)
    return np.clip(img, 0, 1).astype(np.float32)


def tex_windows(rng: np.random.Generator, n: int) -> np.ndarray:
    k = int(rng.choice([2, 4]))  # windows per texture side
    cell = n // k
    y, x = np.mgrid[0:cell, 0:cell]
    wall = _random_color(rng, 0.4, 0.85)
    cellimg = np.broadcast_to(wall, (cell, cell, 3)).copy()
    mx, my = int(cell * rng.uniform(0.2, 0.3)), int(cell * rng.uniform(0.15, 0.3))
    frame = max(2, cell // 32)
    win = (x >= mx) & (x < cell - mx) & (y >= my) & (y < cell - my)
    glass = (x >= mx + frame) & (x < cell - mx - frame) & (y >= my + frame) & (y < cell - my - frame)
    mullion = glass & ((np.abs(x - cell // 2) < frame // 2 + 1) | (np.abs(y - (my + (cell - my) // 2)) < frame // 2 + 1))
    frame_col = _random_color(rng, 0.7, 0.95)
    cellimg[win] = frame_col
    gl = _random_color(rng, 0.05, 0.3)
    grad = (0.6 + 0.4 * (y - my) / max(1, cell - 2 * my)).astype(np.float32)
    cellimg[glass] = gl[None] * grad[glass][:, None]
    cellimg[mullion] = frame_col
    sill = (y >= cell - my) & (y < cell - my + frame) & (x >= mx - frame) & (x < cell - mx + frame)
    cellimg[sill] = wall * 0.6
    img = np.tile(cellimg, (k, k, 1))
    img = img * (1.0 + 0.02 * _fbm(rng, n, beta=2.0))[..., None]
    return np.clip(img, 0, 1).astype(np.float32)


def tex_checker(rng: np.random.Generator, n: int) -> np.ndarray:
    k = int(rng.choice([2, 4, 8]))
    y, x = np.mgrid[0:n, 0:n]
    c = ((y // (n // k)) + (x // (n // k))) % 2
    a, b = _random_color(rng, 0.05, 0.4), _random_color(rng, 0.6, 0.95)
    return np.where(c[..., None] == 1, a, b).astype(np.float32)


def tex_plain(rng: np.random.Generator, n: int) -> np.ndarray:
    base = _random_color(rng, 0.35, 0.9)
    amp = rng.uniform(0.005, 0.03)
    v = _fbm(rng, n, beta=3.5)
    img = base[None, None] * (1.0 + amp * v)[..., None]
    return np.clip(img, 0, 1).astype(np.float32)


def tex_planks(rng: np.random.Generator, n: int) -> np.ndarray:
    k = int(rng.choice([4, 8]))
    pw = n // k
    y, x = np.mgrid[0:n, 0:n]
    plank = x // pw
    # grain: noise stretched along y (low frequency along the board, high across it)
    g = rng.standard_normal((n, n))
    spec = np.fft.rfft2(g)
    fy = np.abs(np.fft.fftfreq(n)[:, None] * n)
    fx = np.fft.rfftfreq(n)[None, :] * n
    amp = 1.0 / (1.0 + (fy / 2.0) ** 2) / (1.0 + (fx / 48.0) ** 2)
    amp[0, 0] = 0
    grain = np.fft.irfft2(spec * amp, s=(n, n)).astype(np.float32)
    grain /= grain.std() + 1e-12
    base = np.array([rng.uniform(0.45, 0.75), rng.uniform(0.3, 0.5), rng.uniform(0.15, 0.3)], np.float32)
    shade = (1.0 + 0.12 * rng.standard_normal(k)).astype(np.float32)[plank]
    img = base[None, None] * (shade * (1.0 + 0.15 * grain))[..., None]
    img[(x % pw) < max(1, pw // 40)] *= 0.4
    return np.clip(img, 0, 1).astype(np.float32)


GENERATORS = {
    "noise": tex_noise,
    "leaves": tex_leaves,
    "blobs": tex_blobs,
    "bricks": tex_bricks,
    "tiles": tex_tiles,
    "windows": tex_windows,
    "checker": tex_checker,
    "plain": tex_plain,
    "planks": tex_planks,
}


def make_texture(kind: str, seed: int, size: int = 512) -> Texture:
    """The procedural texture ``kind`` number ``seed`` (deterministic) at ``size`` texels."""
    if kind not in GENERATORS:
        raise ValueError(f"unknown texture kind {kind!r} (known: {', '.join(GENERATORS)})")
    # A per-kind stream so that texture ``(kind, seed)`` never depends on other draws.
    key = int.from_bytes(hashlib.sha1(f"{kind}:{seed}".encode()).digest()[:8], "little")
    rng = np.random.default_rng(key)
    return Texture(GENERATORS[kind](rng, size), name=f"{kind}:{seed}")


def photo_texture(path: str | Path, seed: int, size: int = 512) -> Texture:
    """A random square crop of the photo at ``path``, resized to ``size`` (wraps with a seam)."""
    import cv2

    from ..images import read_image

    img = read_image(path).astype(np.float32) / 255.0
    rng = np.random.default_rng(seed)
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(0.5, 1.0))
    y0 = int(rng.integers(0, h - side + 1))
    x0 = int(rng.integers(0, w - side + 1))
    crop = img[y0 : y0 + side, x0 : x0 + side]
    crop = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)
    return Texture(crop, name=f"photo:{Path(path).name}:{seed}")


class TextureBank:
    """Memoised textures: ``bank.get(kind, index[, size])``; ``kind="photo"`` draws from ``photo_folder``.

    The cache only saves time: ``get`` returns the same texture whatever was asked before, so
    scenes built from seeds are deterministic.
    """

    def __init__(self, photo_folder: str | Path | None = None, size: int = 512, cache: int = 64):
        self.size = size
        self.photos: list[Path] = []
        if photo_folder is not None:
            from ..errors import SemSfmError
            from ..images import list_images

            root = Path(photo_folder)
            self.photos = [root / n for n in list_images(root)]
            if not self.photos:  # pragma: no cover - list_images raises first
                raise SemSfmError(f"texture folder {root} holds no image")
        self.get = functools.lru_cache(maxsize=cache)(self._get)

    def _get(self, kind: str, index: int, size: int | None = None) -> Texture:
        size = size or self.size
        if kind == "photo":
            if not self.photos:
                raise ValueError("photo textures need TextureBank(photo_folder=...)")
            return photo_texture(self.photos[index % len(self.photos)], index, size)
        return make_texture(kind, index, size)

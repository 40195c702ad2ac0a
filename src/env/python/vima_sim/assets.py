"""Procedural shapes and textures (no asset files).

Shapes are unions of boxes, cylinders and convex prisms that follow the outlines and extents
of the benchmark's objects; textures are small RGB images drawn with numpy and written once per
process as PNG files, because pybullet only loads textures from files.
"""

import colorsys
import math
import os
import struct
import tempfile
import zlib

import numpy as np

# ---------------------------------------------------------------------------------------------
# Colours and textures

PLAIN = {
    "blue": (78, 121, 167), "red": (255, 87, 89), "green": (89, 169, 79),
    "orange": (242, 142, 43), "yellow": (237, 201, 72), "purple": (176, 122, 161),
    "pink": (255, 157, 167), "cyan": (118, 183, 178), "olive": (128, 128, 0),
    "gray": (186, 176, 172),
}
_PAIR_COLOURS = ["red", "yellow", "green", "blue", "purple"]
STRIPE_PAIRS = [(a, b) for i, a in enumerate(_PAIR_COLOURS) for b in _PAIR_COLOURS[i + 1:]]


def darken(rgb):
    """The benchmark's "dark X": HSV value reduced by 0.3, floored at 0."""
    h, s, v = colorsys.rgb_to_hsv(*(c / 255.0 for c in rgb))
    r, g, b = colorsys.hsv_to_rgb(h, s, max(v - 0.3, 0.0))
    return (round(r * 255), round(g * 255), round(b * 255))


for _name in ["blue", "red", "green", "orange", "yellow", "purple", "pink", "cyan"]:
    PLAIN["dark " + _name] = darken(PLAIN[_name])

IMAGE_TEXTURES = ["brick", "tiles", "wooden", "granite", "plastic", "polka dot", "checkerboard",
                  "tiger", "magma", "rainbow"]
STRIPES = [f"{a} and {b} stripe" for a, b in STRIPE_PAIRS]
POLKA = [f"{a} and {b} polka dot" for a, b in STRIPE_PAIRS]
SWIRLS = [f"{c} swirl" for c in _PAIR_COLOURS]
PAISLEYS = [f"{c} paisley" for c in _PAIR_COLOURS]
# The 49 non-dark encyclopedia entries, in encyclopedia order.
ALL_LIGHT_TEXTURES = (IMAGE_TEXTURES + STRIPES + POLKA + SWIRLS + PAISLEYS
                      + ["blue", "red", "green", "orange", "yellow", "purple", "pink", "cyan",
                         "olive"])

TEX = 64  # texture side in pixels: a 0.1 m object covers ~25 px, so 64 is plenty
WHITE = (255, 255, 255)


def _grid():
    y, x = np.mgrid[0:TEX, 0:TEX].astype(np.float64)
    return x, y


def _two(mask, a, b):
    img = np.empty((TEX, TEX, 3), np.uint8)
    img[...] = b
    img[mask] = a
    return img


def _noise(seed, scale):
    # Texture noise uses its own fixed stream so textures never depend on episode seeds.
    return np.random.default_rng(seed).normal(0.0, scale, (TEX, TEX, 1))


def _clip(img):
    return np.clip(img, 0, 255).astype(np.uint8)


def texture_image(name):
    """RGB uint8 (TEX, TEX, 3) for an image texture, or None for a plain colour."""
    base = name
    dark = False
    if name.startswith("dark ") and name not in PLAIN:
        dark = True
        base = name[5:]
    if base in PLAIN:
        return None
    x, y = _grid()
    col = (lambda c: darken(PLAIN[c]) if dark else PLAIN[c])
    white = darken(WHITE) if dark else WHITE
    if base.endswith(" stripe"):
        a, b = base[:-7].split(" and ")
        return _two((x // 8) % 2 == 0, col(a), col(b))
    if base.endswith(" polka dot") and base != "polka dot":
        a, b = base[:-10].split(" and ")
        return _two(_dots(x, y), col(a), col(b))
    if base.endswith(" swirl"):
        r = np.hypot(x - TEX / 2, y - TEX / 2)
        t = np.arctan2(y - TEX / 2, x - TEX / 2)
        return _two(np.sin(r / 3.0 + t * 2) > 0, col(base[:-6]), white)
    if base.endswith(" paisley"):
        c = col(base[:-8])
        return _two(_paisley(x, y), white, c)
    if base == "polka dot":
        return _two(_dots(x, y), (20, 20, 20), (235, 235, 235))
    if base == "checkerboard":
        return _two(((x // 16) + (y // 16)) % 2 == 0, (70, 68, 62), (196, 192, 178))
    if base == "tiles":
        m = ((x % 16) < 2) | ((y % 14) < 2)
        return _clip(_two(m, (60, 60, 58), (150, 149, 142)) + _noise(1, 6))
    if base == "wooden":
        v = np.sin(y / 2.5 + np.sin(x / 9.0) * 1.5)
        img = np.empty((TEX, TEX, 3))
        img[...] = (216, 173, 124)
        img += v[..., None] * np.array([22, 20, 16]) + _noise(2, 4)
        img[(y % 16) < 1] = (150, 110, 70)
        return _clip(img)
    if base == "granite":
        img = np.empty((TEX, TEX, 3))
        img[...] = (178, 190, 187)
        return _clip(img + _noise(3, 28))
    if base == "plastic":
        img = np.empty((TEX, TEX, 3))
        img[...] = (224, 222, 222)
        return _clip(img + _noise(4, 8))
    if base == "tiger":
        v = np.sin(x / 2.2 + np.sin(y / 7.0) * 2.0) > 0.45
        return _two(v, (25, 15, 5), (190, 125, 30))
    if base == "rainbow":
        bands = np.array([(228, 3, 3), (255, 140, 0), (255, 237, 0), (0, 128, 38),
                          (0, 77, 255), (117, 7, 135)], np.uint8)
        return bands[(y.astype(int) * len(bands)) // TEX]
    if base == "brick":
        row = (y // 8).astype(int)
        m = ((y % 8) < 1) | (((x + (row % 2) * 8) % 16) < 1)
        return _clip(_two(m, (220, 210, 200), (170, 90, 70)) + _noise(5, 8))
    if base == "magma":
        v = np.sin(x / 4.0) * np.cos(y / 5.0) + np.sin((x + y) / 7.0)
        return _two(v > 0.9, (255, 120, 20), (50, 10, 4))
    raise KeyError(f"unknown texture {name!r}")


def _dots(x, y):
    cx = (x % 16) - 8
    cy = (y % 16) - 8
    return cx * cx + cy * cy < 20


def _paisley(x, y):
    cx = (x % 32) - 16
    cy = (y % 32) - 16
    head = (cx + 3) ** 2 + (cy + 3) ** 2 < 36
    tail = (np.abs(cx - 4 - 0.5 * (cy - 6)) < 2.0) & (cy > 0) & (cy < 12)
    return head | tail


def plain_rgb(name):
    """The flat colour of a texture: exact for plain colours, else the image mean."""
    if name in PLAIN:
        return PLAIN[name]
    img = texture_image(name)
    return tuple(int(v) for v in img.reshape(-1, 3).mean(0))


def write_png(path, img):
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))

    def chunk(tag, data):
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n"
                + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


_TEX_FILES = {}


def _tex_dir():
    # One directory shared by every process and run, files named by content: a per-process
    # temporary directory was never removed (workers are killed, not finalised) and filled /tmp.
    d = os.path.join(tempfile.gettempdir(), "vima_sim_textures-%d" % os.getuid())
    os.makedirs(d, exist_ok=True)
    return d


def texture_file(name):
    """Path of the PNG for an image texture (written on first use), or None for plain."""
    if name in _TEX_FILES:
        return _TEX_FILES[name]
    img = texture_image(name)
    path = None
    if img is not None:
        digest = zlib.crc32(img.tobytes()) & 0xFFFFFFFF
        stem = "%s-%08x-%dx%d" % (name.replace(" ", "_"), digest, img.shape[0], img.shape[1])
        path = os.path.join(_tex_dir(), stem + ".png")
        if not os.path.exists(path):
            # Write aside and rename: another worker may be writing the same file.
            tmp = "%s.%d.tmp" % (path, os.getpid())
            write_png(tmp, img)
            os.replace(tmp, path)
    _TEX_FILES[name] = path
    return path


# ---------------------------------------------------------------------------------------------
# Shapes. Local frame: x right, y up (as a glyph reads), z up from the table; origin at the
# centre of the bounding box so that the base position is the xy centre of the footprint.

def _bar(x0, y0, x1, y1, w):
    """A stroke from (x0, y0) to (x1, y1) of width w: ("box", (hx, hy), (cx, cy), yaw)."""
    L = math.hypot(x1 - x0, y1 - y0)
    return ("box", (L / 2 + w / 2, w / 2), ((x0 + x1) / 2, (y0 + y1) / 2),
            math.atan2(y1 - y0, x1 - x0))


def _rect(cx, cy, hx, hy):
    return ("box", (hx, hy), (cx, cy), 0.0)


def _cyl(cx, cy, r):
    return ("cyl", r, (cx, cy), 0.0)


def _poly(n, r, rot=math.pi / 2):
    pts = [(r * math.cos(rot + 2 * math.pi * i / n), r * math.sin(rot + 2 * math.pi * i / n))
           for i in range(n)]
    return ("prism", pts, (0.0, 0.0), 0.0)


def _letter(ch):
    t = 0.017
    if ch == "A":
        w, h = 0.090, 0.103
        return [_bar(-w / 2 + t / 2, -h / 2 + t / 2, 0, h / 2 - t / 2, t),
                _bar(w / 2 - t / 2, -h / 2 + t / 2, 0, h / 2 - t / 2, t),
                _rect(0, -0.012, 0.022, t / 2)]
    if ch == "E":
        w, h = 0.058, 0.102
        return [_rect(-w / 2 + t / 2, 0, t / 2, h / 2), _rect(0, h / 2 - t / 2, w / 2, t / 2),
                _rect(-0.004, 0, w / 2 - 0.004, t / 2), _rect(0, -h / 2 + t / 2, w / 2, t / 2)]
    if ch == "G":
        w, h = 0.082, 0.105
        return [_rect(-w / 2 + t / 2, 0, t / 2, h / 2), _rect(0, h / 2 - t / 2, w / 2, t / 2),
                _rect(0, -h / 2 + t / 2, w / 2, t / 2),
                _rect(w / 2 - t / 2, -h / 4, t / 2, h / 4),
                _rect(w / 4, 0, w / 4, t / 2), _rect(w / 2 - t / 2, h / 2 - t, t / 2, t / 2)]
    if ch == "M":
        w, h = 0.092, 0.097
        return [_rect(-w / 2 + t / 2, 0, t / 2, h / 2), _rect(w / 2 - t / 2, 0, t / 2, h / 2),
                _bar(-w / 2 + t, h / 2 - t / 2, 0, -0.015, t),
                _bar(w / 2 - t, h / 2 - t / 2, 0, -0.015, t)]
    if ch == "T":
        w = h = 0.108
        return [_rect(0, h / 2 - t / 2, w / 2, t / 2), _rect(0, -t / 2, t / 2, h / 2 - t / 2)]
    if ch == "V":
        w, h = 0.085, 0.102
        return [_bar(-w / 2 + t / 2, h / 2 - t / 2, 0, -h / 2 + t / 2, t),
                _bar(w / 2 - t / 2, h / 2 - t / 2, 0, -h / 2 + t / 2, t)]
    raise KeyError(ch)


def _ring(r_out, r_in, n=12):
    rm = (r_out + r_in) / 2
    seg = 2 * rm * math.tan(math.pi / n) * 1.08
    parts = []
    for i in range(n):
        a = 2 * math.pi * i / n
        parts.append(("box", (r_out - rm, seg / 2), (rm * math.cos(a), rm * math.sin(a)), a))
    return parts


# name: (kind, nominal size (x, y, z) or ((lo..hi) per axis), real height, symmetry, profile)
# kind "kit": parts in xy, extruded to the real height; others are built by their own rule.
KIT = {
    "letter A": (_letter("A"), 0.144, 0.033, 2 * math.pi),
    "letter E": (_letter("E"), 0.144, 0.033, 2 * math.pi),
    "letter G": (_letter("G"), 0.144, 0.033, 2 * math.pi),
    "letter M": (_letter("M"), 0.136, 0.031, 2 * math.pi),
    "letter R": (_letter("E")[:2] + [_rect(0.0, 0.0, 0.03, 0.0085)], 0.144, 0.033, 2 * math.pi),
    "letter T": (_letter("T"), 0.144, 0.033, 2 * math.pi),
    "letter V": (_letter("V"), 0.144, 0.033, 2 * math.pi),
    "cross": ([_rect(0, 0, 0.048, 0.016), _rect(0, 0, 0.016, 0.048)], 0.128, 0.029, math.pi),
    "diamond": ([("prism", [(0.06, 0), (0, 0.048), (-0.06, 0), (0, -0.048)], (0, 0), 0.0)],
                0.128, 0.029, math.pi),
    "triangle": ([_poly(3, 0.055)], 0.128, 0.029, 2 * math.pi / 3),
    "flower": ([_cyl(0.027, 0, 0.027), _cyl(-0.027, 0, 0.027), _cyl(0, 0.027, 0.027),
                _cyl(0, -0.027, 0.027), _cyl(0, 0, 0.026)], 0.144, 0.033, math.pi / 2),
    "heart": ([_cyl(-0.024, 0.021, 0.027), _cyl(0.024, 0.021, 0.027),
               ("box", (0.034, 0.034), (0.0, -0.006), math.pi / 4)], 0.144, 0.033, 2 * math.pi),
    "hexagon": ([_poly(6, 0.054, 0.0)], (0.128, 0.144), 0.033, math.pi / 3),
    "pentagon": ([_poly(5, 0.052)], (0.128, 0.144), 0.033, 2 * math.pi / 5),
    "L-shaped block": ([_rect(-0.032, 0, 0.016, 0.048), _rect(0.016, -0.032, 0.032, 0.016)],
                       0.128, 0.029, 2 * math.pi),
    "ring": (_ring(0.048, 0.032), 0.128, 0.029, 0.0),
    "round": ([_cyl(0, 0, 0.048)], 0.128, 0.029, 0.0),
    "star": ([_bar(0, 0, 0.05 * math.cos(math.pi / 2 + k * 2 * math.pi / 5),
                   0.05 * math.sin(math.pi / 2 + k * 2 * math.pi / 5), 0.02) for k in range(5)],
             (0.128, 0.144), 0.033, 2 * math.pi / 5),
}

PROFILE = {"block": "square", "shorter block": "square", "pallet": "square", "frame": "square",
           "container": "square", "square": "square", "bowl": "circle", "ring": "circle",
           "round": "circle", "pan": "circle", "disk": "circle"}

BASE_TYPES = {"bowl", "frame", "container", "square", "pallet", "pan"}
HOLLOW = {"frame", "square"}


def profile(name):
    return PROFILE.get(name, "undetermined")


# Mirror axes, as angles in the shape's local frame; each passes through the origin.
MIRROR = {"letter A": math.pi / 2, "letter M": math.pi / 2, "letter T": math.pi / 2,
          "letter V": math.pi / 2, "heart": math.pi / 2, "letter E": 0.0,
          "L-shaped block": math.pi / 4}


def mirror_axis(name):
    return MIRROR.get(name)


def symmetry(name):
    if name in KIT:
        return KIT[name][3]
    if name in ("block", "shorter block"):
        return math.pi / 2
    return 0.0


def nominal_size(name, rng):
    """The nominal (spacing) size, sampled where the benchmark gives a range."""
    if name in KIT:
        s = KIT[name][1]
        if isinstance(s, tuple):
            xy = float(rng.uniform(*s))
            return (xy, xy, xy / 4.0)
        return (s, s, s / 4.0)
    if name == "block":
        return (0.07, 0.07, 0.07)
    if name == "shorter block":
        return (0.07, 0.07, 0.03)
    if name == "bowl":
        return (0.17, 0.17, 0.0)
    if name == "frame":
        return (0.225, 0.225, 0.0)
    if name == "container":
        return (float(rng.uniform(0.15, 0.17)), float(rng.uniform(0.15, 0.17)), 0.05)
    if name == "square":
        return (0.2, 0.04, 0.001)
    if name == "small block":
        return (0.03, 0.03, 0.03)
    if name == "line":
        return (0.25 * 1.35, 0.04, 0.001)
    if name == "three-sided rectangle":
        return (0.27, 0.27, 0.0)
    raise KeyError(f"unknown shape {name!r}")


def parts_3d(name, size, scale_z=1.0):
    """The body as a list of 3-D parts in the local frame, and its half height.

    Parts: ("box", (hx, hy, hz), (x, y, z), yaw) | ("cyl", r, hz, (x, y, z)) |
    ("prism", [(x, y)...], hz, (x, y, z)).
    """
    out = []
    if name in KIT:
        parts, _, h, _ = KIT[name]
        hz = h * scale_z / 2
        for kind, a, (cx, cy), yaw in parts:
            if kind == "box":
                out.append(("box", (a[0], a[1], hz), (cx, cy, 0.0), yaw))
            elif kind == "cyl":
                out.append(("cyl", a, hz, (cx, cy, 0.0)))
            else:
                out.append(("prism", a, hz, (cx, cy, 0.0)))
        return out, hz
    sx, sy, sz = size
    if name in ("block", "shorter block", "small block"):
        return [("box", (sx / 2, sy / 2, sz * scale_z / 2), (0, 0, 0), 0.0)], sz * scale_z / 2
    if name == "bowl":
        hz = 0.069 / 2
        out.append(("cyl", 0.065, 0.003, (0, 0, -hz + 0.003)))
        n, r = 14, 0.09  # pybullet shape arrays hold at most 16 parts: floor + 14 panels
        for i in range(n):
            a = 2 * math.pi * i / n
            out.append(("box", (0.01, r * math.tan(math.pi / n) * 1.1, hz),
                        (r * math.cos(a), r * math.sin(a), 0.0), a))
        return out, hz
    if name == "frame":
        s, b, hz = 0.18 / 2, 0.009 / 2, 0.0015 / 2
        return [("box", (s, b, hz), (0, s - b, 0), 0.0), ("box", (s, b, hz), (0, -s + b, 0), 0.0),
                ("box", (b, s, hz), (s - b, 0, 0), 0.0), ("box", (b, s, hz), (-s + b, 0, 0), 0.0)
                ], hz
    if name == "container":
        hx, hy, hz, t = sx / 2, sy / 2, 0.05 / 1.1 / 2, 0.001
        return [("box", (hx, hy, t), (0, 0, -hz + t), 0.0),
                ("box", (hx, t, hz), (0, hy - t, 0), 0.0), ("box", (hx, t, hz), (0, -hy + t, 0), 0.0),
                ("box", (t, hy, hz), (hx - t, 0, 0), 0.0), ("box", (t, hy, hz), (-hx + t, 0, 0), 0.0)
                ], hz
    if name == "square":
        hz = 0.0005
        return [("box", (0.1, 0.02, hz), (0, 0.1, 0), 0.0), ("box", (0.1, 0.02, hz), (0, -0.1, 0), 0.0),
                ("box", (0.02, 0.1, hz), (0.1, 0, 0), 0.0), ("box", (0.02, 0.1, hz), (-0.1, 0, 0), 0.0)
                ], hz
    if name == "line":
        hz = 0.0005
        return [("box", (sx / 2, sy / 2, hz), (0, 0, 0), 0.0)], hz
    if name == "three-sided rectangle":
        s, b, hz = 0.27 / 2, 0.02, 0.0005
        # Closed side at local -y: with the benchmark's yaw of -pi/2 it faces the robot.
        return [("box", (s, b, hz), (0, -s + b, 0), 0.0), ("box", (b, s, hz), (s - b, 0, 0), 0.0),
                ("box", (b, s, hz), (-s + b, 0, 0), 0.0)], hz
    raise KeyError(f"unknown shape {name!r}")

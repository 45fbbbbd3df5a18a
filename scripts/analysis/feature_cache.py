"""Reading a `seeker features` cache from the analysis scripts: `meta.json`, and per demo the
tokens `<demo>.tokens.f16` ([T, views, Np, D] halves) and the views `<demo>.views.json` (each
view's crop and overlay), with a one-line error naming the file on a missing or short one."""
import json

import numpy as np


def _json(path, expected):
    try:
        with open(path) as f:
            return json.load(f)
    except OSError as e:
        raise SystemExit(f"{path}: {e.strerror}; expected {expected}")
    except json.JSONDecodeError as e:
        raise SystemExit(f"{path}: not JSON ({e}); expected {expected}")


def read_meta(cache):
    """The cache's meta.json: grid, dim, views, stride_px, frame_px, demos."""
    return _json(f"{cache}/meta.json", "the meta.json `seeker features` writes")


def read_tokens(cache, meta, demo):
    """Tokens of one demo (an entry of meta["demos"]), float16 [T, views, Np, D]."""
    g, d, views, t = meta["grid"][0], meta["dim"], meta["views"], demo["frames"]
    path = f"{cache}/{demo['name']}.tokens.f16"
    try:
        raw = np.fromfile(path, dtype=np.float16)
    except OSError as e:
        raise SystemExit(f"{path}: {e.strerror}; expected the tokens `seeker features` writes")
    if raw.size != t * views * g * g * d:
        raise SystemExit(f"{path}: expected {t}x{views}x{g * g}x{d} halves, found {raw.size}")
    return raw.reshape(t, views, g * g, d)


def read_views(cache, demo):
    """Per frame, per view: the crop (top, left, side) and the overlay texture or None."""
    return _json(f"{cache}/{demo['name']}.views.json", "the views `seeker features` writes")

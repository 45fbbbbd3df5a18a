"""EfficientNet-Lite0's token grid in a ROI file's frames, shared by the analysis scripts.

14 x 14 cells of 16 px on the 224 work image, each shifted by 7.5 px (`seeker_model::roi`'s
`offset_px`); `roi/view` (top, left, side) places the work image in the stored frame.
"""
G, STRIDE, OFFSET, INPUT = 14, 16.0, 7.5, 224.0


def to_frame(view, x, y):
    """A point (x, y) of the 224 work image -> the stored frame's pixels, through `roi/view`."""
    top, left, side = view
    s = side / INPUT
    return left + x * s, top + y * s

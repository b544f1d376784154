"""The flat multi-view pixel layout that every per-pixel kernel shares.

Views of different sizes live in one flat buffer: view c owns entries
[offsets[c], offsets[c + 1]), row-major inside the view, so one launch covers every pixel of every
camera (TSDF packing, activation and back-projection; ray casting; the sensor model; visibility
counts). A thread finds its view with `view_of_pixel`.
"""
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def view_of_pixel(offsets: wp.array(dtype=wp.int32), num_views: int, index: int) -> int:
    """Largest c with offsets[c] <= index (offsets non-decreasing, at least num_views entries):
    a binary search, since views may differ in size."""
    lo = int(0)
    hi = num_views - 1
    while lo < hi:
        mid = (lo + hi + 1) / 2
        if offsets[mid] <= index:
            lo = mid
        else:
            hi = mid - 1
    return lo

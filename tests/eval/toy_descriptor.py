"""A cheap learned-style descriptor for report tests: Euclidean distance, key = descriptor."""

import numpy as np

from loopclosure.descriptor import Descriptor


class HistogramDescriptor(Descriptor):
    """Normalised 2-D histogram of ranges x heights: Euclidean-comparable and fast (no network)."""

    name = "histogram"
    dim = 64
    key_dim = 64
    loop_threshold = 1.0

    def describe(self, points, intensity=None, sensor=None):
        ranges = np.linalg.norm(points[:, :2], axis=1)
        hist, _, _ = np.histogram2d(ranges, points[:, 2], bins=(16, 4), range=((0, 40), (-3, 5)))
        return (hist.ravel() / max(hist.sum(), 1)).astype(np.float32)

    def retrieval_key(self, desc):
        return np.asarray(desc, dtype=np.float32)

    def distance(self, query_desc, candidate_desc):
        return float(np.linalg.norm(np.asarray(query_desc) - np.asarray(candidate_desc))), None

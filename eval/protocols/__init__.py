"""Evaluation protocols: cross-session retrieval (`pnv`), KITTI generalisation (`kitti`), loops (`loops`)."""

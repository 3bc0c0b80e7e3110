"""Merging a second session's map into a first: inter-session loops, an anchor, one joint pose graph.

Every keyframe of the second map is matched against the first map's keyframes (descriptor retrieval, then
the first map's ICP verification; the first candidate that verifies is its link). The strongest link (most
inlier points) anchors the second graph in the first's world frame; the second map's keyframes, odometry
chains and loops are copied in with their ids shifted, under new session numbers; the other links join the
graph with the usual consistency test, and the joint graph is optimised. Keyframes added after a merge
continue the merged session's odometry chain.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from odometry.base.errors import DataError
from odometry.base.geometry import invert

if TYPE_CHECKING:
    from loopclosure.closer import LoopCloser
    from loopclosure.types import LoopConstraint

#: iSAM2 iterations after the second session is placed by its anchor.
ANCHOR_ITERATIONS = 3


def merge_maps(target: LoopCloser, other: LoopCloser, id_offset: int | None = None) -> list[LoopConstraint]:
    """Merge ``other`` into ``target`` (which is changed); returns the verified inter-session loops.

    Keyframe ids of ``other`` are shifted by ``id_offset`` (default: one past ``target``'s largest id). Raises
    ``DataError`` (nothing merged) when a map is empty, when the ids would collide, or when no loop links the
    sessions.
    """
    if not target.keyframes or not other.keyframes:
        raise DataError("cannot merge an empty map")
    offset = max(target.keyframes) + 1 if id_offset is None else int(id_offset)
    clash = {k + offset for k in other.keyframes} & set(target.keyframes)
    if clash:
        raise DataError(f"id_offset {offset} makes keyframe ids collide (e.g. {min(clash)})")
    links = inter_session_loops(target, other, offset)
    if not links:
        raise DataError("no verified loop links the two sessions: maps not merged")
    anchor = max(links, key=lambda c: c.num_inliers)
    _adopt(target, other, offset, anchor)
    for con in links:
        if con is not anchor and not target.graph.add_loop(
            con.match_id, con.query_id, con.relative_pose, con.information
        ):
            con.accepted, con.reason = False, "inconsistent"
    target.constraints.extend(links)
    return links


def inter_session_loops(target: LoopCloser, other: LoopCloser, offset: int) -> list[LoopConstraint]:
    """For each described keyframe of ``other``, the first of its candidates in ``target`` that verifies, as a
    constraint from the shifted id (``id + offset``) to the ``target`` keyframe."""
    links = []
    for old_id in sorted(other.keyframes):
        kf = other.keyframes[old_id]
        if kf.descriptor is None:
            continue
        for cand in target.detector.rank(kf.descriptor)[: target.config.detector.max_candidates]:
            query = other.verifier.get(old_id)
            con = target.verifier.verify(
                old_id + offset, cand.match_id, cand.descriptor_distance, cand.yaw, query=query
            )
            if con.accepted:
                links.append(con)
                break
    return links


def _adopt(target: LoopCloser, other: LoopCloser, offset: int, anchor: LoopConstraint) -> None:
    """Copy ``other``'s keyframes, odometry and loops into ``target``, placed by the anchor loop."""
    theirs = other.optimized_poses()
    ours = target.optimized_poses()
    T_world_other = ours[anchor.match_id] @ anchor.relative_pose @ invert(theirs[anchor.query_id - offset])
    base_session = max(k.session for k in target.keyframes.values()) + 1
    for old_id in sorted(other.keyframes):
        original = other.keyframes[old_id]
        kf = dataclasses.replace(original, id=old_id + offset, session=base_session + original.session)
        target.adopt_keyframe(kf, T_world_other @ theirs[old_id])
    for con in other.constraints:
        moved = dataclasses.replace(con, query_id=con.query_id + offset, match_id=con.match_id + offset)
        if moved.accepted:
            target.graph.add_loop(moved.match_id, moved.query_id, moved.relative_pose, moved.information, check=False)
        target.constraints.append(moved)
    target.graph.add_loop(anchor.match_id, anchor.query_id, anchor.relative_pose, anchor.information, check=False)
    target.graph.optimize(iterations=ANCHOR_ITERATIONS)

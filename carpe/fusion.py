"""Face-in-body-box fusion (Kuroiwa et al., section 3.3, eqs. 5-8).

A recognised face box (x_t) identifies person box i when it lies entirely inside it:
x_t_min >= x_i_min, y_t_min >= y_i_min, x_t_max <= x_i_max, y_t_max <= y_i_max.

Gap closed: the paper does not say what happens when several person boxes contain the face (people
overlapping). We take the box whose top centre is nearest the face centre — a face sits at the top
of its own body box — and, if two boxes are equally near, none (an ambiguous face decides nothing).
"""

from __future__ import annotations

import numpy as np

from carpe.reid.carpe_id import FaceEvidence
from carpe.types import Faces, Tracks


def face_inside(face: np.ndarray, body: np.ndarray, margin: float = 0.0) -> bool:
    """Eqs. (5)-(8), with an optional pixel margin for boxes that clip the face by a few pixels."""
    return bool(
        face[0] >= body[0] - margin
        and face[1] >= body[1] - margin
        and face[2] <= body[2] + margin
        and face[3] <= body[3] + margin
    )


def owner_of_face(face: np.ndarray, tracks: Tracks, margin: float = 0.0) -> int | None:
    """The track id whose box holds `face` (eqs. 5-8), disambiguated as the module docstring says."""
    centre_x = (face[0] + face[2]) / 2.0
    centre_y = (face[1] + face[3]) / 2.0
    best: list[tuple[float, int]] = []
    for track_id, body in zip(tracks.ids.tolist(), tracks.boxes, strict=True):
        if face_inside(face, body, margin):
            top_centre = ((body[0] + body[2]) / 2.0, body[1])
            best.append((float(np.hypot(centre_x - top_centre[0], centre_y - top_centre[1])), int(track_id)))
    if not best:
        return None
    best.sort()
    if len(best) > 1 and best[0][0] == best[1][0]:
        return None
    return best[0][1]


def face_evidence(faces: Faces, tracks: Tracks, target_name: str | None, margin: float = 0.0) -> FaceEvidence:
    """What the recognised faces of a frame say about its tracks."""
    target_track: int | None = None
    names: dict[int, str] = {}
    for face, name in zip(faces.boxes, faces.names, strict=True):
        if name is None:
            continue
        owner = owner_of_face(face, tracks, margin)
        if owner is None:
            continue
        if owner in names and names[owner] != name:
            names[owner] = ""  # two different enrolled faces in one box: it tells us nothing
            continue
        names[owner] = name
    names = {track: name for track, name in names.items() if name}
    if target_name is not None:
        owners = [track for track, name in sorted(names.items()) if name == target_name]
        target_track = owners[0] if len(owners) == 1 else None  # the target face in two boxes decides nothing
    others = tuple(sorted(track for track, name in names.items() if name != target_name))
    return FaceEvidence(target_track=target_track, other_tracks=others, face_names=dict(sorted(names.items())))

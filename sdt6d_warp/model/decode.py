"""Network outputs -> object poses (paper Sec. 3.6): votes, DBSCAN, per-cluster aggregation, batched ICP.

For the voxels of I' with p_obj > vote_tau, each vote is the voxel centre plus its predicted
offset: a point near its object's centre. `cluster.dbscan` groups the votes of every scene at
once (eps relative to the smallest object diameter; scenes never share a cluster). Per cluster:
  class       weighted majority: argmax over objects of sum(p_obj x p_class)
  confidence  of a voxel: p_obj x p_class(cluster's class)
  members     the top_fraction most confident voxels (at least top_min)
  translation the mean of the members' votes (the object's bounding-box centre in the world)
  rotation    the chordal L2 mean of the members' rotations (the SVD projection of their sum onto
              SO(3); Hartley et al., "Rotation averaging", 2013), after each member's rotation is
              replaced by its symmetric equivalent R S nearest to the most confident member's:
              voxels of a symmetric part may settle on different equivalents (the Chamfer loss
              cannot tell them apart), and averaging a nut's 0 and 60 degree answers gives 30
  score       the members' mean confidence x (1 - exp(-cluster size / score_size_scale)), in [0, 1]
The model->world pose then places the model's bounding-box centre on the translation. Every step
is a sort or a scatter over all votes of the batch; no Python loop runs over voxels or clusters.

Refinement: one `icp.batched_icp` call for every instance of the batch, each against the scene
points (FusedScene.icp_points) within icp_radius_rel x its diameter of its predicted centre,
correspondences up to icp_distance_rel x its own diameter (not another detection's).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..cluster import dbscan
from ..icp import batched_icp
from ..sparse.ops import voxel_centers
from ..sparse.tensor import SparseTensor
from .config import DecodeConfig
from .heads import ranks_within
from .objects import ObjectSet
from .sdt6d import SDT6DOutput


@dataclass
class Detections:
    """Detected instances of a batch: scene index, class, BOP obj_id, score, model->world poses
    (after ICP where it ran; `poses_voted` before it)."""

    batch: torch.Tensor  # (L,) int64
    classes: torch.Tensor  # (L,) int64
    obj_ids: torch.Tensor  # (L,) int64
    scores: torch.Tensor  # (L,) float32
    poses: torch.Tensor  # (L, 4, 4) float32
    poses_voted: torch.Tensor  # (L, 4, 4) float32
    fitness: torch.Tensor | None = None  # (L,) ICP fitness

    def __len__(self) -> int:
        return self.batch.shape[0]

    def of_scene(self, b: int) -> "Detections":
        m = self.batch == b
        pick = lambda t: None if t is None else t[m]  # noqa: E731
        return Detections(*(pick(getattr(self, f)) for f in ("batch", "classes", "obj_ids", "scores", "poses",
                                                              "poses_voted", "fitness")))


def project_to_rotation(M: torch.Tensor) -> torch.Tensor:
    """(L, 3, 3) nearest rotations (Frobenius) to M: U diag(1, 1, det(U V^T)) V^T."""
    U, _, Vh = torch.linalg.svd(M.double())
    d = torch.det(U @ Vh)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=1))
    return (U @ D @ Vh).float()


def align_to_reference(R: torch.Tensor, group: torch.Tensor, conf: torch.Tensor, num_groups: int,
                       symmetries: torch.Tensor) -> torch.Tensor:
    """Each rotation R_i (M, 3, 3) replaced by R_i S (S among its symmetries (M, S, 3, 3)) nearest,
    in the Frobenius norm, to the most confident rotation of its group."""
    if symmetries.shape[1] == 1:
        return R
    rank = ranks_within(group, conf, num_groups)
    ref_row = torch.zeros(num_groups, dtype=torch.long, device=R.device)
    ref_row[group[rank == 0]] = torch.nonzero(rank == 0).squeeze(1)
    ref = R[ref_row[group]]
    candidates = torch.einsum("mij,msjk->msik", R.float(), symmetries.float())
    best = (candidates - ref[:, None].float()).square().sum((2, 3)).argmin(1)
    return candidates[torch.arange(len(R), device=R.device), best]


def _empty(device) -> Detections:
    z = torch.zeros(0, dtype=torch.long, device=device)
    p = torch.zeros((0, 4, 4), dtype=torch.float32, device=device)
    return Detections(z, z.clone(), z.clone(), torch.zeros(0, device=device), p, p.clone())


def aggregate_votes(x: SparseTensor, out: SDT6DOutput, objects: ObjectSet, config: DecodeConfig) -> Detections:
    """Votes -> DBSCAN -> one pose per cluster (no ICP)."""
    device = x.device
    if out.selected is None or len(out.selected) == 0:
        return _empty(device)
    sel = out.selected
    p_obj = out.obj_prob[sel]
    p_cls = out.cls_prob[sel][:, 1:]
    voter = torch.nonzero(p_obj > config.vote_tau).squeeze(1)
    if len(voter) == 0:
        return _empty(device)
    voxel = out.selected_index[voter]
    votes = (voxel_centers(x)[voxel] + out.offsets[voter].double()).float()
    batch = x.indices[voxel, 0].long()
    eps = config.dbscan_eps_rel * float(objects.diameters.min())
    labels = dbscan(votes, eps, config.dbscan_min_samples, batch=batch.to(torch.int32)).long()
    member = torch.nonzero(labels >= 0).squeeze(1)
    if len(member) == 0:
        return _empty(device)
    cl = labels[member]
    n_clusters = int(cl.max()) + 1
    p_o, p_c = p_obj[voter[member]], p_cls[voter[member]]
    weight = torch.zeros((n_clusters, p_c.shape[1]), device=device).index_add_(0, cl, p_o[:, None] * p_c)
    cls_of_cluster = weight.argmax(1)
    conf = p_o * p_c.gather(1, cls_of_cluster[cl][:, None]).squeeze(1)
    size = torch.bincount(cl, minlength=n_clusters)
    take = torch.maximum(torch.ceil(config.top_fraction * size.float()).long(),
                         torch.full_like(size, config.top_min)).clamp(max=size)
    chosen = ranks_within(cl, conf, n_clusters) < take[cl]
    cc = cl[chosen]
    n_chosen = torch.bincount(cc, minlength=n_clusters).clamp(min=1)
    centre = torch.zeros((n_clusters, 3), dtype=torch.float64, device=device)
    centre.index_add_(0, cc, votes[member][chosen].double())
    centre = (centre / n_chosen[:, None]).float()
    R_chosen = align_to_reference(out.rotations[voter[member]][chosen], cc, conf[chosen], n_clusters,
                                  objects.symmetries.to(device)[cls_of_cluster[cc]])
    rot_sum = torch.zeros((n_clusters, 3, 3), dtype=torch.float64, device=device)
    rot_sum.index_add_(0, cc, R_chosen.double())
    R = project_to_rotation(rot_sum)
    mean_conf = torch.zeros(n_clusters, device=device).index_add_(0, cc, conf[chosen]) / n_chosen
    score = mean_conf * (1 - torch.exp(-size.float() / config.score_size_scale))
    cluster_batch = torch.zeros(n_clusters, dtype=torch.long, device=device).index_put_((cl,), batch[member])
    # at most max_per_scene per scene, best first
    keep = ranks_within(cluster_batch, score, x.batch_size) < config.max_per_scene
    order = torch.nonzero(keep).squeeze(1)
    order = order[torch.argsort(-score[order], stable=True)]
    order = order[torch.argsort(cluster_batch[order], stable=True)]
    classes = cls_of_cluster[order]
    poses = torch.eye(4, device=device).repeat(len(order), 1, 1)
    poses[:, :3, :3] = R[order]
    model_centre = objects.centres.to(device)[classes]
    poses[:, :3, 3] = centre[order] - torch.einsum("lij,lj->li", R[order], model_centre)
    obj_ids = torch.as_tensor(objects.obj_ids, device=device)[classes]
    return Detections(cluster_batch[order], classes, obj_ids, score[order], poses, poses.clone())


def refine(det: Detections, icp_points: list[torch.Tensor], objects: ObjectSet, config: DecodeConfig) -> Detections:
    """Batched ICP of every detection against the scene points near its predicted centre."""
    if len(det) == 0 or config.icp_iterations == 0:
        return det
    device = det.poses.device
    pts = torch.cat([p.to(device) for p in icp_points])
    pts_batch = torch.cat([torch.full((len(p),), i, dtype=torch.long, device=device) for i, p in enumerate(icp_points)])
    diam = objects.diameters.to(device)[det.classes]
    centre = det.poses[:, :3, 3] + torch.einsum("lij,lj->li", det.poses[:, :3, :3], objects.centres.to(device)[det.classes])
    pairs = []
    chunk = max(1, (1 << 24) // max(len(det), 1))
    for s in range(0, len(pts), chunk):  # chunks of points, so the point x instance mask stays small
        p, b = pts[s:s + chunk], pts_batch[s:s + chunk]
        near = (torch.cdist(p, centre) <= (config.icp_radius_rel * diam)[None, :]) & (b[:, None] == det.batch[None, :])
        q, inst = torch.nonzero(near, as_tuple=True)
        pairs.append((q + s, inst))
    q = torch.cat([a for a, _ in pairs])
    inst = torch.cat([b for _, b in pairs])
    result = batched_icp(pts[q].contiguous(), inst.to(torch.int32), objects.surface_points.to(device),
                         objects.surface_batch.to(device), det.poses, instance_model=det.classes.to(torch.int32),
                         max_iterations=config.icp_iterations,
                         max_correspondence_distance=config.icp_distance_rel * diam)  # each its own
    return Detections(det.batch, det.classes, det.obj_ids, det.scores, result.transformation.float(), det.poses_voted,
                      result.fitness.float())


def decode(x: SparseTensor, out: SDT6DOutput, objects: ObjectSet, config: DecodeConfig,
           icp_points: list[torch.Tensor] | None = None) -> Detections:
    """aggregate_votes, then refine when scene points are given."""
    det = aggregate_votes(x, out, objects, config)
    return det if icp_points is None else refine(det, icp_points, objects, config)


"""PointNet++ (single-scale grouping) in Flax NNX: per-point unit-norm embeddings.

Architecture (after the yanx27 PyTorch PointNet++ ``sem_seg`` SSG used by UniGarmentManip):
set abstraction levels (FPS centres, ball query, shared MLP on ``[relative xyz / radius, features]``,
max pool over valid neighbours), then feature propagation levels (3-NN inverse-distance
interpolation, concatenation with the skip features, shared MLP) back to every input point, and a
head giving a ``embed_dim`` vector normalised to unit length. The correspondence score of two
points is the dot product of their embeddings, in ``[-1, 1]``.

Inputs are first centred and scaled into the unit ball (:func:`smdjax.dense.ops.normalize_cloud`),
so radii are fractions of the object size ("scaled to object size"). The planar teacher is the
same network with ``planar=True``: it sees the XY projection ``Pi_xy`` of the cloud.

Shapes: ``points (B, N, 3) [m]``, ``mask (B, N) bool`` -> ``embeddings (B, N, D)``. Padding rows
(mask False) get zero embeddings and never influence valid rows.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from smdjax.dense import ops


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Hyper-parameters of :class:`PointNet2` (hashable, static).

    The defaults are UniGarmentManip's: set abstraction at 1024/256/64/16 centres with radii
    0.1/0.2/0.4/0.8 (unit-ball units), 32 neighbours, and a 64-d unit-norm embedding.

    Attributes:
      sa_points: centres per set-abstraction level.
      sa_radii: ball radii per level, as a fraction of the object's radius (unit ball).
      sa_neighbors: neighbours per ball.
      sa_mlps: shared-MLP widths per level.
      fp_mlps: feature-propagation MLP widths, coarsest level first (one per SA level).
      head_width: hidden width of the embedding head.
      embed_dim: embedding size D.
      planar: project inputs on the XY plane (the planar teacher).
      xyz_features: feed the normalised coordinates as point features to the first level (as the
        reference implementation does when a cloud has no other channels), so every level knows
        where in the object it is, not only the local shape.
      canonical_frame: rotate the normalised cloud into its principal axes
        (:func:`smdjax.dense.ops.principal_frame`) so that arbitrary 3D poses reach the network in
        a consistent orientation (up to the sign ambiguities of symmetric shapes).
      normal_features: the first level also sees each centre's surface normal (PCA of its ball,
        oriented towards the cameras: ``viewpoints`` of :meth:`PointNet2.__call__`, or +z when
        none are given), so a surface facing the camera and one facing away differ.
      sampler: centre sampling, ``"fps"`` (exact sequential FPS) or ``"blocked"`` (FPS inside
        ``sampler_blocks`` Z-order blocks in parallel, :func:`smdjax.dense.ops.sample_centers`).
      sampler_blocks: blocks of the ``"blocked"`` sampler at the largest levels.
      layer_offset: a second head predicts, for every point, the offset [m] to the other layer of
        a two-layer cloth at the same template ``(u, v)`` (``PointNet2.__call__(..., offsets=True)``):
        where a bag's unseen layer lies relative to the seen one (trained by
        :func:`smdjax.dense.losses.layer_offset_loss`; used by ``transfer_keypoints(hidden="offset")``).
    """

    sa_points: tuple[int, ...] = (1024, 256, 64, 16)
    sa_radii: tuple[float, ...] = (0.1, 0.2, 0.4, 0.8)
    sa_neighbors: tuple[int, ...] = (32, 32, 32, 32)
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 512))
    fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 256), (256, 128), (128, 128, 128))
    head_width: int = 128
    embed_dim: int = 64
    planar: bool = False
    xyz_features: bool = True
    canonical_frame: bool = True
    normal_features: bool = False
    sampler: str = "fps"
    sampler_blocks: int = 8
    layer_offset: bool = False

    def __post_init__(self):
        if self.sampler not in ("fps", "blocked"):
            raise ValueError(f"sampler must be 'fps' or 'blocked', got {self.sampler!r}")
        n = len(self.sa_points)
        if not (len(self.sa_radii) == len(self.sa_neighbors) == len(self.sa_mlps) == len(self.fp_mlps) == n):
            raise ValueError("sa_points, sa_radii, sa_neighbors, sa_mlps and fp_mlps need one entry per level")
        if any(a < b for a, b in zip(self.sa_points, self.sa_points[1:])):
            raise ValueError(f"sa_points must not increase, got {self.sa_points}")
        if self.layer_offset and self.canonical_frame:
            raise ValueError("layer_offset needs canonical_frame=False (offsets are predicted in the input frame)")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NetworkConfig:
        def tup(x):
            return tuple(tup(v) for v in x) if isinstance(x, (list, tuple)) else x

        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - fields
        if unknown:
            raise ValueError(f"unknown network config keys {sorted(unknown)}")
        return cls(**{k: tup(v) for k, v in d.items()})


# A small configuration (about 8x fewer FLOPs) for CPU training and the committed checkpoint.
SMALL_CONFIG = NetworkConfig(
    sa_points=(512, 128, 32, 8),
    sa_radii=(0.1, 0.2, 0.4, 0.8),
    sa_neighbors=(16, 16, 16, 8),
    sa_mlps=((32, 32, 64), (64, 64, 128), (128, 128, 192), (192, 192, 256)),
    fp_mlps=((192, 192), (192, 128), (128, 128), (128, 128)),
    head_width=128,
    embed_dim=64,
)

# A compact configuration for 512-point clouds: what the committed checkpoint was trained with on
# the shared 2-core CPU (see docs/dense.md).
COMPACT_CONFIG = NetworkConfig(
    sa_points=(256, 64, 16, 4),
    sa_radii=(0.1, 0.2, 0.4, 0.8),
    sa_neighbors=(16, 16, 8, 4),
    sa_mlps=((32, 32, 64), (64, 64, 128), (128, 128, 256), (256, 256, 256)),
    fp_mlps=((256, 256), (256, 128), (128, 128), (128, 128)),
    head_width=128,
    embed_dim=64,
)

# A thin configuration (about 4x fewer FLOPs than COMPACT_CONFIG) for training on a shared 2-core CPU.
THIN_CONFIG = NetworkConfig(
    sa_points=(256, 64, 16, 4),
    sa_radii=(0.1, 0.2, 0.4, 0.8),
    sa_neighbors=(16, 16, 8, 4),
    sa_mlps=((16, 16, 32), (32, 32, 64), (64, 64, 128), (128, 128, 128)),
    fp_mlps=((128, 128), (128, 64), (64, 64), (64, 64)),
    head_width=64,
    embed_dim=64,
)

# A tiny configuration for tests.
TINY_CONFIG = NetworkConfig(
    sa_points=(32, 16, 8, 4),
    sa_radii=(0.2, 0.4, 0.8, 1.6),
    sa_neighbors=(8, 8, 4, 4),
    sa_mlps=((8, 16), (16, 16), (16, 32), (32, 32)),
    fp_mlps=((32,), (32,), (16,), (16,)),
    head_width=16,
    embed_dim=8,
)


class SharedMLP(nnx.Module):
    """Point-wise ``Linear -> LayerNorm -> ReLU`` stack: ``(..., C_in) -> (..., widths[-1])``."""

    def __init__(self, in_features: int, widths: tuple[int, ...], *, rngs: nnx.Rngs):
        layers, norms = [], []
        for w in widths:
            layers.append(nnx.Linear(in_features, w, rngs=rngs))
            norms.append(nnx.LayerNorm(w, rngs=rngs))
            in_features = w
        self.layers = nnx.List(layers)
        self.norms = nnx.List(norms)

    def __call__(self, x: jax.Array) -> jax.Array:
        for layer, norm in zip(self.layers, self.norms):
            x = jax.nn.relu(norm(layer(x)))
        return x


class SetAbstraction(nnx.Module):
    """One SSG set-abstraction level.

    ``(xyz (B, N, 3), features (B, N, C) | None, mask (B, N))`` ->
    ``(centres (B, S, 3), pooled features (B, S, C_out), centre mask (B, S))``.
    """

    def __init__(
        self, num_centers, radius, num_neighbors, in_features, widths, *, rngs: nnx.Rngs,
        normals: bool = False, sampler: str = "fps", blocks: int = 8,
    ):  # fmt: skip
        self.num_centers = num_centers
        self.radius = radius
        self.num_neighbors = num_neighbors
        self.normals = normals
        self.sampler, self.blocks = sampler, blocks
        self.mlp = SharedMLP(in_features + 3 + (3 if normals else 0), widths, rngs=rngs)

    def __call__(self, xyz, features, mask, viewpoints=None):
        k = min(self.num_neighbors, xyz.shape[1])

        def one(xyz_b, feat_b, mask_b, view_b):
            centers_idx = ops.sample_centers(xyz_b, self.num_centers, mask_b, self.sampler, self.blocks)
            centers = xyz_b[centers_idx]
            center_mask = mask_b[centers_idx]
            idx, valid = ops.ball_query(centers, xyz_b, self.radius, k, mask_b)
            rel = (xyz_b[idx] - centers[:, None, :]) / self.radius
            parts = [rel] if feat_b is None else [rel, ops.take_rows(feat_b, idx)]
            if self.normals:
                n = ops.group_normals(rel, valid, ops.view_directions(centers, view_b))
                parts.append(jnp.broadcast_to(n[:, None, :], rel.shape))
            return centers, jnp.concatenate(parts, axis=-1), valid & center_mask[:, None], center_mask

        feats = features if features is not None else jnp.zeros(xyz.shape[:2] + (0,), xyz.dtype)
        if viewpoints is None:
            centers, grouped, valid, center_mask = jax.vmap(lambda a, f, m: one(a, f, m, None))(xyz, feats, mask)
        else:
            centers, grouped, valid, center_mask = jax.vmap(one)(xyz, feats, mask, viewpoints)
        h = self.mlp(grouped)  # (B, S, k, C_out)
        h = jnp.where(valid[..., None], h, -jnp.inf)
        pooled = jnp.max(h, axis=2)
        pooled = jnp.where(jnp.any(valid, axis=2)[..., None], pooled, 0.0)
        return centers, pooled, center_mask


class FeaturePropagation(nnx.Module):
    """One feature-propagation level: interpolate coarse features onto fine points, fuse skips.

    ``(fine xyz (B, N, 3), fine features (B, N, C1) | None, fine mask, coarse xyz (B, S, 3),
    coarse features (B, S, C2), coarse mask)`` -> ``(B, N, widths[-1])``.
    """

    def __init__(self, in_features: int, widths: tuple[int, ...], *, rngs: nnx.Rngs):
        self.mlp = SharedMLP(in_features, widths, rngs=rngs)

    def __call__(self, xyz1, feat1, mask1, xyz2, feat2, mask2):
        interp = jax.vmap(ops.three_nn_interpolate)(xyz1, xyz2, feat2, mask2)
        h = interp if feat1 is None else jnp.concatenate([interp, feat1], axis=-1)
        return self.mlp(h) * mask1[..., None]


class PointNet2(nnx.Module):
    """PointNet++ SSG correspondence network: ``(points (B, N, 3) [m], mask (B, N)) -> (B, N, D)``.

    Output rows are unit-norm for valid points and zero for padding.
    """

    def __init__(self, config: NetworkConfig, *, rngs: nnx.Rngs):
        self.config = config
        sa, channels = [], [3]  # level-0 skip features: the normalised xyz
        c = 3 if config.xyz_features else 0
        levels = zip(config.sa_points, config.sa_radii, config.sa_neighbors, config.sa_mlps)
        for i, (s, r, k, widths) in enumerate(levels):
            sa.append(
                SetAbstraction(
                    s, r, k, c, widths, rngs=rngs, normals=config.normal_features and i == 0,
                    sampler=config.sampler, blocks=config.sampler_blocks,
                )
            )  # fmt: skip
            c = widths[-1]
            channels.append(c)
        self.sa = nnx.List(sa)
        fp = []
        coarse = channels[-1]
        for level, widths in enumerate(config.fp_mlps):
            skip = channels[len(channels) - 2 - level]
            fp.append(FeaturePropagation(coarse + skip, widths, rngs=rngs))
            coarse = widths[-1]
        self.fp = nnx.List(fp)
        self.head = SharedMLP(coarse, (config.head_width,), rngs=rngs)
        self.out = nnx.Linear(config.head_width, config.embed_dim, rngs=rngs)
        self.offset_out = nnx.Linear(config.head_width, 3, rngs=rngs) if config.layer_offset else None

    def __call__(
        self, points: jax.Array, mask: jax.Array | None = None, viewpoints: jax.Array | None = None, offsets=False
    ):
        """Embeddings ``(B, N, D)`` of ``points (B, N, 3)`` [m] with ``mask (B, N)``.

        ``viewpoints``: optional ``(B, C, 3)`` [m] camera centres in the clouds' frame (used only
        by ``normal_features``: normals are oriented towards them; ``None``: towards +z).
        ``offsets`` (static; needs ``config.layer_offset``): also return the layer offsets
        ``(B, N, 3)`` [m], as ``(embeddings, offsets)``.
        """
        if offsets and self.offset_out is None:
            raise ValueError("offsets=True needs a model built with NetworkConfig(layer_offset=True)")
        if mask is None:
            mask = jnp.ones(points.shape[:2], bool)
        mask = jnp.asarray(mask, bool)
        xyz, centroid, scale = jax.vmap(lambda p, m: ops.normalize_cloud(p, m, self.config.planar))(points, mask)
        if self.config.canonical_frame:
            xyz = jax.vmap(ops.principal_frame)(xyz, mask)
        views = None
        if viewpoints is not None and self.config.normal_features and not self.config.canonical_frame:
            views = (jnp.asarray(viewpoints, points.dtype) - centroid[:, None, :]) / scale[:, None, None]
        levels = [(xyz, xyz, mask)]
        feats = xyz if self.config.xyz_features else None
        cur_xyz, cur_mask = xyz, mask
        for i, layer in enumerate(self.sa):
            cur_xyz, feats, cur_mask = layer(cur_xyz, feats, cur_mask, views if i == 0 else None)
            levels.append((cur_xyz, feats, cur_mask))
        coarse_xyz, coarse_feat, coarse_mask = levels[-1]
        for i, layer in enumerate(self.fp):
            fine_xyz, fine_feat, fine_mask = levels[len(levels) - 2 - i]
            coarse_feat = layer(fine_xyz, fine_feat, fine_mask, coarse_xyz, coarse_feat, coarse_mask)
            coarse_xyz, coarse_mask = fine_xyz, fine_mask
        feat = self.head(coarse_feat)
        h = self.out(feat)
        h = h / jnp.sqrt(jnp.sum(h * h, axis=-1, keepdims=True) + 1e-12)
        if not offsets:
            return h * mask[..., None]
        # Predicted in the normalised frame (unit ball); metres by the cloud's scale.
        return h * mask[..., None], self.offset_out(feat) * scale[:, None, None] * mask[..., None]


def make_network(config: NetworkConfig = NetworkConfig(), seed: int = 0) -> PointNet2:
    """Build a freshly initialised :class:`PointNet2` (deterministic for a seed)."""
    return PointNet2(config, rngs=nnx.Rngs(seed))

"""Instance-aware mapping: 2D stone masks carried into the 3D voxel map and fused over views.

Paper, "Mapping and segmentation" (Fig. 6, C to F), one update per camera image:

1. the LiDAR sweeps acquired since the previous image are integrated into the voxel map
   (``perception.mapping``: self-seen points of the machine removed);
2. returns are projected onto the current image plane with the believed poses (LiDAR odometry
   and the calibrated camera-LiDAR extrinsics: ``SiteFrame.T_world_camera``). The paper projects
   the new sweeps; by default we project the recent returns the map keeps, new ones included
   (``InstanceMapConfig.project``: the LiDARs see much that the camera is not looking at);
3. generalized hidden point removal from the camera centre discards the returns the camera cannot
   see (``perception.visibility``; the camera and the LiDARs sit apart). Two tests of ours come
   with it: returns behind the machine's own arm (its boxes from the kinematic state) and returns
   behind the map's own surface (a z-buffer of its voxels) are hidden too;
4. the 2D masks segment the visible returns: one 3D segment per mask;
5. each stone instance already in the map takes its best-fitting segment of this view; the
   assignment is one-to-one (Hungarian, on the voxel IoU between the segment and the part of the
   instance that this view sees) and needs a minimum IoU; remaining segments start new instances;
6. every visible return votes, weighted by its mask's score, for its instance in its voxel
   (returns in no mask vote for background, returns on a mask's outline do not vote);
7. the returns in voxels new to the map are also projected into the last few images (our
   extension, ``InstanceMapConfig.reproject_frames``): they pass the same visibility tests from
   those cameras and vote, at a lower weight, by those images' masks, for the instance each mask
   was given (a mask that had too few returns then is associated or starts an instance now).
   On the simulated site the camera often sees a stone from one pose and the arm LiDAR returns
   from it only at the next one, and without this those returns meet only small masks or none;
8. graph-based label diffusion regularises the voxel labels (``perception.diffusion``);
9. an instance whose voxel graph has a cheap normalized cut, two touching stones that a mask
   joined, is split in two (our extension, ``perception.splitting``); its votes move with it;
   and two touching instances whose common boundary is dear to cut, fragments of one stone that
   a later image shows in one mask, are merged (also ours).

The result per instance (``StoneInstance``): its points, voxels, confidence and the history of its
observations, the input of grasp planning. Figures (AP50, recall, time per frame, with and without
hidden point removal and diffusion) come from ``benchmarks/perception.py``.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from drystone.errors import InputError
from drystone.geometry.camera import pixel_indices, project
from drystone.geometry.transforms import check_transform
from drystone.perception.diffusion import DiffusionConfig, diffuse_voxel_map, edge_weights
from drystone.perception.mapping import MappingConfig, VoxelMap, unpack_keys
from drystone.perception.splitting import MergeConfig, SplitConfig, adjacent_normalized_cuts, split_joined_instances
from drystone.perception.visibility import hidden_by_boxes, hidden_point_removal, splat_depth_image


@dataclass(frozen=True, kw_only=True)
class InstanceMapConfig:
    """Parameters of the instance map; the two switches are the ablations of the acceptance test."""

    mapping: MappingConfig = field(default_factory=MappingConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    project: str = "map"
    """Which points are projected into each image: "sweeps", the returns of the sweeps acquired
    since the previous image (the paper), or "map", the recent returns the map keeps in every voxel
    (``MappingConfig.points_per_voxel``), the new sweeps included. "map" is our extension: a 360
    degree cabin LiDAR and an arm LiDAR see much that the camera, looking elsewhere at that moment,
    does not, and those returns would otherwise never be labelled; the stored returns of a stone
    also occlude, for hidden point removal, what lies behind it. Measured on simulated piles in
    benchmarks/perception.py."""
    hidden_point_removal: bool = True
    """Discard returns the camera cannot see before reading the masks (paper: "crucial")."""
    machine_occlusion: bool = True
    """Returns behind the machine's own body (its boxes at the time of the image, from the
    kinematic state: the last sweep's ``self_boxes``, inflated by ``machine_occlusion_margin_m``)
    are hidden. Self-seen returns are removed from the map, so hidden point removal cannot know that
    the arm hangs in front of the camera; without this, everything behind it votes background."""
    machine_occlusion_margin_m: float = 0.02
    """Inflation of the body boxes for the occlusion test (the arm is 1.5-3 m from the camera,
    where 2 cm are 3-6 pixels of a 640 x 480 image)."""
    zbuffer_occlusion: bool = True
    """After hidden point removal, also hide returns lying more than ``zbuffer_tolerance_m``
    behind the map's own surface at their pixel (the map's voxels drawn as a z-buffer). Our
    addition: hidden point removal needs the occluder's returns to be dense around the hidden
    ones, and a stone seen sparsely by the cabin LiDAR lets returns of the stone behind it through
    onto its mask."""
    zbuffer_tolerance_m: float = 0.08
    """Depth margin of the z-buffer test: 1.6 voxels (a voxel's splat at a grazing angle spans
    more depth than its size). Measured on simulated piles: 0.05 m hid visible surface, 0.1 m
    and more let the stone behind through again."""
    hpr_kernel: str = "exponential"
    """Kernel of generalized HPR: "exponential" or "spherical" (``perception.visibility``)."""
    hpr_parameter: float | None = None
    """The kernel's parameter; None: the documented default of ``perception.visibility``."""
    hpr_cell_m: float | None = 0.02
    """HPR runs on the means of cubes of this side (``hidden_point_removal(cell_m=...)``): about
    2x faster on a frame of 55k returns for the same accuracy; None: on the raw returns."""
    label_diffusion: bool = True
    """Regularise labels by diffusion; off: each voxel takes the label with most votes."""
    split: SplitConfig | None = field(default_factory=SplitConfig)
    """After each update, split the instances whose voxel graph (the diffusion's edge weights)
    has a normalized cut below ``SplitConfig.max_normalized_cut`` where a kept image shows the two
    sides in two different masks: a learned mask that joins two touching stones in the view that
    founds an instance leaves one instance over both, and the later views that part them cannot
    undo it (``perception.splitting``). The moving side's votes and label state go to the
    instance its parting mask was given, when that one is smaller than the side (it was started
    for the mask and the older votes outweighed it), else to a new instance that inherits the
    observations; so the next views associate with each stone. Our extension; None: no splitting
    (the paper). Measured with the shipped segmenter on simulated tuning piles (seeds 2000-2003 /
    2004-2007, not the benchmark's), 6 views: AP50 (> 30 % visible) 0.925 / 0.864 without, 0.949 /
    0.888 with; recall 0.927 / 0.871 without, 0.955 / 0.897 with (a side always moving to a new
    instance: 0.934 / 0.888; always to its mask's instance: 0.945 / 0.852)."""
    merge: MergeConfig | None = field(default_factory=MergeConfig)
    """After splitting, merge the touching instances whose common boundary is dear to cut (the
    surface runs on smoothly across it, Ncut above ``MergeConfig.min_normalized_cut``) where a kept
    image shows both mostly in one mask: a mask that covered part of a stone founds an instance,
    and the masks of later views that cover the whole stone keep the parts apart
    (``merged_mask_cover``) (``perception.splitting``). Our extension; None: no merging (the
    paper). Measured with the shipped segmenter, 6 views, on simulated tuning piles (seeds
    2008-2015 / 2016-2023, not the benchmark's): AP50 (> 30 % visible) 0.853 / 0.875 without,
    0.865 / 0.898 with; recall 0.866 / 0.896 without, 0.871 / 0.905 with; precision 0.75 / 0.72
    without, 0.86 / 0.85 with (fragments are false instances). Threshold 0.05 and 0.15 on the
    first set: AP50 0.857 and 0.851; without the image test: 0.846. On the benchmark's 8 held-out
    piles (``benchmarks/perception.py --piles 8``) AP50 0.849 without, 0.841 with; recall 0.870
    and 0.856; precision 0.70 and 0.83."""
    min_segment_points: int = 20
    """Segments with fewer visible returns are ignored (a sliver of a mask on a distant stone)."""
    min_segment_voxels: int = 3
    """Segments covering fewer voxels are ignored."""
    min_match_iou: float = 0.2
    """Lowest voxel IoU between a segment and the visible part of an instance for them to be
    associated; lower, the segment starts a new instance. The view-restricted IoU of a correct
    pair is typically 0.5-0.9; 0.2 leaves room for pose error and partial masks."""
    min_match_voxels: int = 3
    """Fewest voxels a segment must share with an instance to be associated with it."""
    merged_mask_cover: float | None = 0.5
    """A segment that covers at least this share of the voxels this view sees of an instance
    other than its own comes from a mask that spans stones the map already tells apart (the
    learned masks often join two touching stones in one view and part them in the next); its
    returns in that instance's voxels vote for that instance, not for the mask's. Our extension.
    None: every return in a mask votes for the mask's instance (the paper). Measured with the
    shipped segmenter on 4 simulated tuning piles (seeds 2000-2003, not the benchmark's), 6 views:
    AP50 (> 30 % visible) 0.910 with None, 0.925 with 0.5 (0.3 and 0.7: 0.92-0.93); on the
    benchmark's first 4 piles 0.787 and 0.831; with truth masks 0.947 either way."""
    boundary_ignore_px: int = 1
    """Returns projecting within this many pixels of a mask's boundary do not vote: a boundary
    pixel is part stone and part background, a return projects anywhere in it, and the
    calibration error (0.3 degrees: 3 pixels at 640 x 480) shifts the projection; a distant stone
    a dozen pixels across would get many background votes from its outline. 0: all vote.
    Measured: 2 lowered AP50 on simulated piles (too few votes left on small stones)."""
    background_vote: float = 0.2
    """Weight of the background vote of a visible return that falls in no mask, relative to a
    mask's score. Below 1 because most wrong background votes are on stones (returns near a
    mask's outline, hidden ones let through, small stones a view's masks miss), while a stone vote
    on terrain is rarer and diffusion stops it at the concave crease where the stone meets the
    ground. Measured with the shipped segmenter, 6 views, stones over 30 % visible, 0.5 against
    0.2: on 8 tuning piles (seeds 2008-2015) recall 0.879 and 0.904 (199 and 203 of 227 stones),
    AP50 0.877 and 0.903, precision 0.874 and 0.889; on 24 piles no training or tuning used (seeds
    3000-3023) recall 0.901 and 0.914 (582 and 591 of 649), AP50 0.898 and 0.912, precision 0.885
    and 0.895; on the benchmark's 8 piles recall 0.907 and 0.914 (198 and 199 of 218), AP50 0.904
    and 0.912, precision 0.880 and 0.867. With earlier segmenters 1.0 and 0.25 both lowered AP50."""
    dilation_rings: int = 2
    """Diffusion updates voxels holding instance mass and this many rings of neighbours around
    them (the rest of the terrain keeps its state, which saves the cost of large maps)."""
    min_instance_voxels: int = 5
    """Instances holding fewer voxels are not reported by ``instances()``."""
    reproject_frames: int = 5
    """How many earlier images the map keeps (masks, pose, the instance each mask was given) to
    label the voxels that later sweeps add: the returns of each update that fall in voxels new to
    the map are also projected into these images, pass the same visibility tests from their
    cameras and vote by their masks (a mask whose segment was too small then may start or join
    an instance now). Our extension: on simulated piles the camera sees many stones one or two
    poses before the LiDARs return from them, and those returns met no mask that showed the
    stone large. 0: each image labels only what the map holds when it is taken (the paper).
    Measured (truth masks, 4 held-out piles, 6 views, with the first cabin-LiDAR mount, whose
    beams the cab roof mostly blocked: `drystone.sim.site_views.MachineConfig.cabin_lidar_m`): AP50
    (> 30 % visible) 0.74 with 0, 0.81 with 5 (2: 0.76)."""
    reproject_weight: float = 0.5
    """Weight of those late votes relative to the votes of the image being integrated: the new
    returns are mostly ones the earlier camera could not see (the far sides, the ground behind
    the stones), so its visibility tests let a larger share of wrong ones through (with truth
    masks, 50-85 % of the late returns voting in a mask lie on that mask's stone, 83-93 % of the
    current image's). Measured (oracle, 4 piles, 6 views): 0.25, 0.5, 1.0 give AP50 (> 30 %
    visible) 0.80, 0.81, 0.79."""
    reproject_hpr: bool = False
    """Also run hidden point removal for the earlier images (over the map's points in their
    view). Off by default: the machine's body and the z-buffer test the late returns there;
    measured, HPR as well gave AP50 (> 30 % visible) 0.79 against 0.79 without, at 1.5x the
    cost."""

    def __post_init__(self) -> None:
        if self.project not in ("sweeps", "map"):
            raise InputError(f"project must be 'sweeps' or 'map', got {self.project!r}")
        if self.hpr_kernel not in ("exponential", "spherical"):
            raise InputError(f"hpr_kernel must be 'exponential' or 'spherical', got {self.hpr_kernel!r}")
        if self.min_segment_points < 1 or self.min_segment_voxels < 1 or self.min_instance_voxels < 1:
            raise InputError("min_segment_points, min_segment_voxels and min_instance_voxels must be >= 1")
        if self.merged_mask_cover is not None and not 0.0 < self.merged_mask_cover <= 1.0:
            raise InputError(f"merged_mask_cover must be in (0, 1] or None, got {self.merged_mask_cover}")
        if not 0.0 < self.min_match_iou <= 1.0:
            raise InputError(f"min_match_iou must be in (0, 1], got {self.min_match_iou}")
        if not self.reproject_weight >= 0:
            raise InputError(f"reproject_weight must be >= 0, got {self.reproject_weight}")
        if not self.background_vote >= 0 or self.dilation_rings < 0 or self.boundary_ignore_px < 0 or self.reproject_frames < 0:
            raise InputError("background_vote, dilation_rings, boundary_ignore_px and reproject_frames must be >= 0")


@dataclass(frozen=True, kw_only=True, eq=False)
class _View:
    """One image as the map keeps it: its masks as a label image, and the instance each mask
    was given (-1 while its segment was too small: returns that arrive later may still start one)."""

    frame_index: int
    intrinsics: object
    T_world_camera: np.ndarray
    self_boxes: tuple
    label_image: np.ndarray
    """(H, W) int32 mask index per pixel, -1 none."""
    band: np.ndarray | None
    """(H, W) bool the pixels near a mask outline (no votes), None when not used."""
    scores: np.ndarray
    instance_of_mask: np.ndarray
    """(K,) int64, filled in as segments are associated."""


@dataclass(frozen=True, kw_only=True)
class StoneObservation:
    """One view's evidence for an instance."""

    frame_index: int
    mask_index: int
    """Index of the mask in that frame's segmentation."""
    mask_score: float
    segment_points: int
    """Visible returns inside the mask."""
    segment_voxels: int
    overlap_iou: float
    """Voxel IoU with the instance when associated (0 for the view that created the instance)."""


@dataclass(frozen=True, kw_only=True, eq=False)
class StoneInstance:
    """A stone found in the map."""

    id: int
    """Instance id (>= 1; 0 is the background label)."""
    points: np.ndarray
    """(N, 3) world frame: the recent raw returns in the instance's voxels."""
    voxels: np.ndarray
    """(M, 3) int64 voxel indices; voxel ijk covers [ijk, ijk + 1) * voxel_size_m."""
    voxel_size_m: float
    confidence: float
    """In [0, 1]: mean label probability of its voxels x mean mask score x n / (n + 1) for n
    observations (one view is weaker evidence than several). Ranks instances for AP."""
    observations: tuple[StoneObservation, ...]

    @property
    def voxel_centres(self) -> np.ndarray:
        """(M, 3) world frame."""
        return (self.voxels + 0.5) * self.voxel_size_m


@dataclass(frozen=True, kw_only=True)
class FrameReport:
    """What one update did and how long it took."""

    frame_index: int
    points: int
    """Returns integrated from this frame's sweeps."""
    projected: int
    """Points projected into the image (the sweeps' or the map's, see ``InstanceMapConfig.project``)."""
    in_image: int
    """Of those, the ones projecting inside the image in front of the camera."""
    visible: int
    """Of those, the ones the visibility tests kept (machine body, hidden point removal, z-buffer)."""
    segments: int
    matched: int
    created: int
    seconds: dict[str, float]
    """Time per step: integrate, project, visibility, associate, vote, reproject (the new voxels in
    the kept earlier images), diffuse, split (splitting and merging instances), total."""


class InstanceMap:
    """The voxel map with stone instances, updated one ``SiteFrame`` and ``Segmentation`` at a time."""

    def __init__(self, config: InstanceMapConfig = InstanceMapConfig()) -> None:
        self.config = config
        self.voxel_map = VoxelMap(config.mapping)
        self._observations: dict[int, list[StoneObservation]] = {}
        self._next_id = 1
        self._labels = np.zeros(0, dtype=np.int64)
        self._confidence = np.zeros(0)
        self._kept: list[_View] = []
        self._edges: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.reports: list[FrameReport] = []

    # ----- the update --------------------------------------------------------------------
    def update(self, frame, segmentation, *, frame_index: int | None = None) -> FrameReport:
        """Integrate ``frame.sweeps``, project them into ``frame.image`` with the believed
        ``frame.T_world_camera``, segment them by ``segmentation`` (masks at the image's
        resolution), associate, vote, label the new voxels in the kept earlier images, and diffuse
        (module docstring)."""
        frame_index = len(self.reports) if frame_index is None else int(frame_index)
        seconds: dict[str, float] = {}
        start = clock = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            seconds[name] = now - clock
            clock = now

        intrinsics = frame.image.intrinsics
        T_world_camera = check_transform(frame.T_world_camera, name="frame.T_world_camera")
        masks = np.asarray(segmentation.masks, dtype=bool)
        scores = np.asarray(segmentation.scores, dtype=float)
        if masks.ndim != 3 or masks.shape[1:] != (intrinsics.height, intrinsics.width):
            raise InputError(f"segmentation masks must be (K, {intrinsics.height}, {intrinsics.width}), got {masks.shape}")

        vmap = self.voxel_map
        born_from = vmap.sweeps_integrated
        integrated = [vmap.integrate(sweep) for sweep in frame.sweeps]
        new_points = sum(len(s.points_world) for s in integrated)
        if self.config.project == "map":
            points, slots = vmap.points, vmap.point_voxels
        else:
            points = np.concatenate([s.points_world for s in integrated]) if integrated else np.zeros((0, 3))
            slots = vmap.lookup(points)  # after every sweep's crop
            known = slots >= 0
            points, slots = points[known], slots[known]
        lap("integrate")

        # Masks do not overlap in a Segmentation; should they, the higher score wins.
        label_image = np.full(masks.shape[1:], -1, dtype=np.int32)
        for k in np.argsort(scores, kind="stable"):
            label_image[masks[k]] = k
        band = boundary_band(label_image, self.config.boundary_ignore_px) if self.config.boundary_ignore_px else None
        view = _View(frame_index=frame_index, intrinsics=intrinsics, T_world_camera=T_world_camera,
                     self_boxes=tuple(frame.sweeps[-1].self_boxes) if frame.sweeps else (), label_image=label_image,
                     band=band, scores=scores, instance_of_mask=np.full(len(masks), -1, dtype=np.int64))
        uv, depth = project(intrinsics, T_world_camera, points)
        row, col, inside = pixel_indices(intrinsics, uv, depth)
        lap("project")
        visible = self._visible(view, points, depth, row, col, inside, hpr=self.config.hidden_point_removal)
        lap("visibility")

        current = self._current_labels()
        votes: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        n_segments, matched, created = self._label_view(view, points[visible], slots[visible], row[visible], col[visible],
                                                        current, votes)
        lap("associate")
        self._cast_votes(votes)
        lap("vote")

        # The new voxels in the kept earlier images (InstanceMapConfig.reproject_frames).
        if self._kept:
            late = vmap.birth[slots] >= born_from
            late_points, late_slots = points[late], slots[late]
            hpr = self.config.hidden_point_removal and self.config.reproject_hpr
            if hpr:
                map_points = vmap.points
                map_points = map_points[vmap.birth[vmap.point_voxels] < born_from]
            votes = []
            for kept in (reversed(self._kept) if len(late_points) else ()):
                kept_uv, kept_depth = project(kept.intrinsics, kept.T_world_camera, late_points)
                kept_row, kept_col, kept_inside = pixel_indices(kept.intrinsics, kept_uv, kept_depth)
                if not kept_inside.any():
                    continue
                occluders = None
                if hpr:
                    occluder_uv, occluder_depth = project(kept.intrinsics, kept.T_world_camera, map_points)
                    occluders = map_points[pixel_indices(kept.intrinsics, occluder_uv, occluder_depth)[2]]
                seen = self._visible(kept, late_points, kept_depth, kept_row, kept_col, kept_inside, hpr=hpr,
                                     occluders=occluders)
                _, m, c = self._label_view(kept, late_points[seen], late_slots[seen], kept_row[seen], kept_col[seen],
                                           current, votes, weight=self.config.reproject_weight)
                matched, created = matched + m, created + c
            self._cast_votes(votes)
        if self.config.reproject_frames:
            self._kept = [*self._kept, view][-self.config.reproject_frames :]
        lap("reproject")

        self._labels, self._confidence = self._regularise()
        lap("diffuse")
        view_masks = self._kept_view_masks()  # shared: splitting does not move voxels
        if self.config.split is not None:
            self._split_joined(view_masks)
        if self.config.merge is not None:
            self._merge_fragments(view_masks)
        lap("split")
        seconds["total"] = time.perf_counter() - start
        report = FrameReport(frame_index=frame_index, points=new_points, projected=len(points), in_image=int(inside.sum()),
                             visible=int(visible.sum()), segments=n_segments, matched=matched, created=created,
                             seconds=seconds)
        self.reports.append(report)
        return report

    def _visible(self, view: _View, points: np.ndarray, depth: np.ndarray, row: np.ndarray, col: np.ndarray,
                 inside: np.ndarray, *, hpr: bool, occluders: np.ndarray | None = None) -> np.ndarray:
        """(N,) bool: the points of ``points`` (N, 3) projecting ``inside`` the image of ``view``
        (at ``depth``, pixel ``row``, ``col``) that its camera sees: not behind the machine's body,
        kept by hidden point removal (run together with ``occluders`` (M, 3), returns that may
        hide them and are not asked about), not behind the z-buffer of the map's voxels in view."""
        vmap = self.voxel_map
        centre = view.T_world_camera[:3, 3]
        visible = inside.copy()
        if self.config.machine_occlusion and len(view.self_boxes) and visible.any():
            visible[visible] = ~hidden_by_boxes(points[visible], centre, view.self_boxes,
                                                margin_m=self.config.machine_occlusion_margin_m)
        if hpr and visible.any():
            asked = int(visible.sum())
            cloud = points[visible] if occluders is None or not len(occluders) else np.vstack([points[visible], occluders])
            visible[visible] = hidden_point_removal(cloud, centre, kernel=self.config.hpr_kernel,
                                                   parameter=self.config.hpr_parameter, cell_m=self.config.hpr_cell_m)[:asked]
        if self.config.zbuffer_occlusion and visible.any():
            map_uv, map_depth = project(view.intrinsics, view.T_world_camera, vmap.means)
            _, _, in_view = pixel_indices(view.intrinsics, map_uv, map_depth)
            zbuffer = splat_depth_image(view.intrinsics, view.T_world_camera, vmap.means[in_view], vmap.config.voxel_size_m)
            visible[visible] = depth[visible] <= zbuffer[row[visible], col[visible]] + self.config.zbuffer_tolerance_m
        return visible

    def _label_view(self, view: _View, points: np.ndarray, slots: np.ndarray, row: np.ndarray, col: np.ndarray,
                    current: np.ndarray, votes: list, weight: float = 1.0) -> tuple[int, int, int]:
        """Segment the visible returns ``points`` (N, 3) (voxel ``slots``, pixel ``row``, ``col``)
        by the masks of ``view``, associate the segments of its masks that have no instance yet
        (``view.instance_of_mask`` -1) with the map's instances or start new ones, and append
        their votes to ``votes``. ``current`` (V,) are the labels the association compares with;
        voxels that get their first stone votes here take that label in it, so that later views
        of the same update associate with the instances this one started. Returns (segments
        formed, matched, created)."""
        masks_of_view = view.instance_of_mask
        scores = view.scores
        mask_of_point = view.label_image[row, col] if len(points) else np.zeros(0, dtype=np.int64)
        fresh = masks_of_view[np.clip(mask_of_point, 0, None)] < 1 if len(masks_of_view) else np.zeros(len(points), dtype=bool)
        candidates = np.where((mask_of_point >= 0) & fresh, mask_of_point, -1)
        segments = self._segments(candidates, slots, len(masks_of_view))
        assignment, ious, covered = self._associate(segments, current, np.unique(slots))
        matched = created = 0
        for s, (mask_index, segment_voxels, n_points) in enumerate(segments):
            if assignment[s] >= 1:
                instance_id, overlap = int(assignment[s]), float(ious[s])
                matched += 1
            else:
                instance_id, overlap = self._next_id, 0.0
                self._next_id += 1
                self._observations[instance_id] = []
                created += 1
            masks_of_view[mask_index] = instance_id
            self._observations[instance_id].append(StoneObservation(
                frame_index=view.frame_index, mask_index=int(mask_index), mask_score=float(scores[mask_index]),
                segment_points=int(n_points), segment_voxels=len(segment_voxels), overlap_iou=overlap))

        point_label = np.zeros(len(points), dtype=np.int64)  # background unless in a kept mask
        weight_of_point = np.full(len(points), self.config.background_vote)
        in_mask = mask_of_point >= 0
        if in_mask.any():
            point_label[in_mask] = masks_of_view[mask_of_point[in_mask]]  # -1: its segment was too small
            weight_of_point[in_mask] = scores[mask_of_point[in_mask]]
        # A mask spanning instances the map tells apart votes for each of them in its voxels
        # (InstanceMapConfig.merged_mask_cover).
        for (mask_index, _, _), others in zip(segments, covered):
            others = others[others != masks_of_view[mask_index]]
            if len(others):
                theirs = (mask_of_point == mask_index) & np.isin(current[slots], others)
                point_label[theirs] = current[slots[theirs]]
        voting = point_label >= 0
        if view.band is not None and len(points):
            voting &= ~view.band[row, col]
        votes.append((slots[voting], point_label[voting], weight_of_point[voting] * weight))
        stone = voting & (point_label >= 1)
        unlabelled = current[slots[stone]] < 0
        current[slots[stone][unlabelled]] = point_label[stone][unlabelled]
        return len(segments), matched, created

    def _cast_votes(self, votes: list) -> None:
        """Add the (slots, labels, weights) of ``votes`` to the map's vote counts."""
        vmap = self.voxel_map
        vmap.ensure_labels(self._next_id)
        if not votes:
            return
        slots = np.concatenate([v[0] for v in votes])
        labels = np.concatenate([v[1] for v in votes])
        weights = np.concatenate([v[2] for v in votes])
        if not len(slots):
            return
        n_labels = vmap.label_count
        cell, inverse = np.unique(slots * n_labels + labels, return_inverse=True)
        vmap.votes[cell // n_labels, cell % n_labels] += np.bincount(inverse.ravel(), weights=weights).astype(np.float32)

    def _segments(self, mask_of_point: np.ndarray, slots: np.ndarray, n_masks: int) -> list[tuple[int, np.ndarray, int]]:
        """[(mask index, unique voxel slots, returns)] of the masks with enough visible returns."""
        segments = []
        in_mask = mask_of_point >= 0
        if not in_mask.any():
            return segments
        order = np.argsort(mask_of_point[in_mask], kind="stable")
        masks_sorted = mask_of_point[in_mask][order]
        slots_sorted = slots[in_mask][order]
        bounds = np.searchsorted(masks_sorted, np.arange(n_masks + 1))
        for k in range(n_masks):
            members = slots_sorted[bounds[k] : bounds[k + 1]]
            if len(members) < self.config.min_segment_points:
                continue
            voxels = np.unique(members)
            if len(voxels) >= self.config.min_segment_voxels:
                segments.append((k, voxels, len(members)))
        return segments

    def _associate(self, segments, current: np.ndarray,
                   visible_voxels: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """Instance id (or -1) and IoU per segment: for each instance, its best-fitting segment of this
        view (one-to-one, maximum total IoU, at least ``min_match_iou`` and ``min_match_voxels``);
        and per segment the instances it covers (``merged_mask_cover``; its own among them).

        The IoU compares the segment's voxels that the map had already labelled with the
        instance's voxels this view sees: voxels seen for the first time (the side of a stone that
        a new pose reveals) carry no label yet and would only dilute it."""
        from scipy.optimize import linear_sum_assignment

        assignment = np.full(len(segments), -1, dtype=np.int64)
        ious = np.zeros(len(segments))
        covered = [np.zeros(0, dtype=np.int64) for _ in segments]
        if not segments or self._next_id <= 1:
            return assignment, ious, covered
        n_labels = self._next_id
        seen = current[visible_voxels]
        visible_size = np.bincount(seen[seen >= 1], minlength=n_labels).astype(float)
        iou = np.zeros((len(segments), n_labels))
        for s, (_, voxels, _) in enumerate(segments):
            labels = current[voxels]
            known = float(np.sum(labels >= 0))
            overlap = np.bincount(labels[labels >= 1], minlength=n_labels).astype(float)
            union = known + visible_size - overlap
            iou[s] = np.divide(overlap, union, out=np.zeros(n_labels), where=(union > 0) & (overlap >= self.config.min_match_voxels))
            if self.config.merged_mask_cover is not None:
                covers = (overlap >= self.config.min_match_voxels) & (overlap >= self.config.merged_mask_cover * visible_size)
                covered[s] = np.flatnonzero(covers[1:]) + 1
        iou[:, 0] = 0.0
        rows, cols = linear_sum_assignment(-iou)
        good = iou[rows, cols] >= self.config.min_match_iou
        assignment[rows[good]] = cols[good]
        ious[rows[good]] = iou[rows[good], cols[good]]
        return assignment, ious, covered

    def _current_labels(self) -> np.ndarray:
        """(V,) label per voxel now (new voxels unlabelled): the diffused state, or the votes."""
        source = self.voxel_map.label_state if self.config.label_diffusion else self.voxel_map.votes
        if source.shape[1] == 0 or len(source) == 0:
            return np.full(len(source), -1, dtype=np.int64)
        best = source.argmax(axis=1)
        return np.where(source[np.arange(len(source)), best] > 0, best, -1)

    def _regularise(self) -> tuple[np.ndarray, np.ndarray]:
        vmap = self.voxel_map
        votes = vmap.votes
        n = vmap.size
        if n == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0)
        if not self.config.label_diffusion:
            total = votes.sum(axis=1)
            best = votes.argmax(axis=1)
            confidence = np.divide(votes[np.arange(n), best], total, out=np.zeros(n), where=total > 0)
            labels = np.where(total > 0, best, -1)
            vmap.label_state[:] = votes / np.maximum(total, 1e-12)[:, None]
            return labels.astype(np.int64), confidence
        mass = votes[:, 1:].sum(axis=1) + vmap.label_state[:, 1:].sum(axis=1)
        active = mass > 0
        for _ in range(self.config.dilation_rings):
            _, j, _ = vmap.neighbour_pairs(1, slots=np.flatnonzero(active))
            active[j] = True
        result = diffuse_voxel_map(vmap, active=active, config=self.config.diffusion)
        self._edges = result.edges
        return result.labels, result.confidence

    def _instance_graph(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The directed edges (i, j) and weights of the voxel graph around the stone voxels: the
        diffusion's, or computed the same way without diffusion."""
        vmap = self.voxel_map
        if self.config.label_diffusion and self._edges is not None:
            return self._edges
        stone = np.flatnonzero(self._labels >= 1)
        i, j, _ = vmap.neighbour_pairs(1, slots=stone)
        involved = np.unique(np.concatenate([stone, j]))
        normals = np.zeros((vmap.size, 3))
        normals[involved] = vmap.normals(involved)[0]
        return i, j, edge_weights(vmap.means, normals, i, j, vmap.config.voxel_size_m, self.config.diffusion)

    def _kept_view_masks(self):
        """For each kept image, lazily: (V,) bool the voxels its camera sees (body and frame,
        no HPR) and (V,) the mask index each of them falls in (-1 none)."""
        vmap = self.voxel_map
        cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

        def masks_of(k: int) -> tuple[np.ndarray, np.ndarray]:
            if k not in cache:
                view, means = self._kept[k], vmap.means
                uv, depth = project(view.intrinsics, view.T_world_camera, means)
                row, col, inside = pixel_indices(view.intrinsics, uv, depth)
                seen = self._visible(view, means, depth, row, col, inside, hpr=False)
                mask = np.full(len(means), -1, dtype=np.int64)
                mask[seen] = view.label_image[row[seen], col[seen]]
                cache[k] = seen, mask
            return cache[k]

        return masks_of

    @staticmethod
    def _majority_mask(voxels: np.ndarray, seen: np.ndarray, mask: np.ndarray, min_seen: int) -> int | None:
        """The mask holding most (at least half) of the seen ``voxels``, None when fewer than
        ``min_seen`` are seen or most are in no mask."""
        shown = mask[voxels[seen[voxels]]]
        if len(shown) < min_seen:
            return None
        values, counts = np.unique(shown, return_counts=True)
        best = int(np.argmax(counts))
        if values[best] < 0 or counts[best] < 0.5 * len(shown):
            return None
        return int(values[best])

    def _split_joined(self, view_masks) -> None:
        """Split the instances that join touching stones (``InstanceMapConfig.split``), moving one
        side's votes and label state to the instance it goes to."""
        vmap = self.voxel_map
        stone = np.flatnonzero(self._labels >= 1)
        if not len(stone):
            return
        i, j, weights = self._instance_graph()
        min_seen = self.config.split.min_voxels_seen

        def parting_view(parent: int, part: np.ndarray, rest: np.ndarray):
            """The split, if a kept image shows the two sides mostly in two different masks: the
            side whose mask went to another instance moves to it (to a new one if neither did)."""
            for k, view in enumerate(self._kept):
                seen, mask = view_masks(k)
                majority = [self._majority_mask(voxels, seen, mask, min_seen) for voxels in (part, rest)]
                if None not in majority and majority[0] != majority[1]:
                    part_goes, rest_goes = (int(view.instance_of_mask[m]) for m in majority)
                    if part_goes == parent:
                        return False, adopter(rest_goes, parent, len(rest))
                    return True, adopter(part_goes, parent, len(part))
            return None

        sizes = np.bincount(self._labels[stone], minlength=self._next_id)

        def adopter(instance: int, parent: int, moving: int) -> int:
            """The instance a side moves to: the one its parting mask was given when that holds
            fewer voxels than the side (it was started for the mask and the older votes outweighed
            it), else a new one (0)."""
            return instance if instance >= 1 and instance != parent and sizes[instance] < moving else 0

        decide = parting_view if self.config.split.parted_by_a_view else None
        labels, made = split_joined_instances(self._labels, i, j, weights, self._next_id, self.config.split, decide=decide)
        if not made:
            return
        self._next_id += sum(is_new for _, _, is_new in made)
        vmap.ensure_labels(self._next_id)
        for parent, child, is_new in made:
            if is_new:
                self._observations[child] = list(self._observations.get(parent, ()))
        moved = np.flatnonzero(labels != self._labels)
        source, target = self._labels[moved], labels[moved]
        for table in (vmap.votes, vmap.label_state):
            table[moved, target] += table[moved, source]
            table[moved, source] = 0.0
        self._labels = labels

    def _merge_fragments(self, view_masks) -> None:
        """Merge the touching instances that are fragments of one stone (``InstanceMapConfig.merge``):
        the smaller takes the larger's id, with its votes, label state and observations. An
        instance merges at most once per update."""
        config = self.config.merge
        labels = self._labels
        if not (labels >= 1).any():
            return
        i, j, weights = self._instance_graph()
        sizes = np.bincount(labels[labels >= 1], minlength=self._next_id)

        def joined_by_a_view(a: np.ndarray, b: np.ndarray) -> bool:
            for k in range(len(self._kept)):
                seen, mask = view_masks(k)
                first = self._majority_mask(a, seen, mask, config.min_voxels_seen)
                if first is not None and first == self._majority_mask(b, seen, mask, config.min_voxels_seen):
                    return True
            return False

        vmap, touched = self.voxel_map, set()
        for a, b, ncut in adjacent_normalized_cuts(labels, i, j, weights):
            if ncut <= config.min_normalized_cut:
                break
            if a in touched or b in touched:
                continue
            if config.joined_by_a_view and not joined_by_a_view(np.flatnonzero(labels == a), np.flatnonzero(labels == b)):
                continue
            keep, gone = (a, b) if sizes[a] >= sizes[b] else (b, a)
            labels[labels == gone] = keep
            for view in self._kept:  # their masks vote for the merged instance from now on
                view.instance_of_mask[view.instance_of_mask == gone] = keep
            for table in (vmap.votes, vmap.label_state):
                table[:, keep] += table[:, gone]
                table[:, gone] = 0.0
            self._observations[keep] = sorted([*self._observations.get(keep, ()), *self._observations.pop(gone, ())],
                                              key=lambda o: o.frame_index)
            touched |= {a, b}

    # ----- results -----------------------------------------------------------------------
    @property
    def voxel_labels(self) -> np.ndarray:
        """(V,) int64 the label of each voxel of ``voxel_map`` after the last update (0 background,
        k >= 1 instance k, -1 unlabelled)."""
        return self._labels

    @property
    def voxel_confidence(self) -> np.ndarray:
        """(V,) the probability of that label."""
        return self._confidence

    def instances(self) -> list[StoneInstance]:
        """The stone instances holding at least ``min_instance_voxels`` voxels, by id."""
        labels, confidence = self._labels, self._confidence
        vmap = self.voxel_map
        if len(labels) == 0:
            return []
        sizes = np.bincount(labels[labels >= 1], minlength=self._next_id)
        mean_confidence = np.bincount(labels[labels >= 1], weights=confidence[labels >= 1], minlength=self._next_id)
        point_label = labels[vmap.point_voxels] if len(vmap.point_voxels) else np.zeros(0, dtype=np.int64)
        keys = vmap.keys
        result = []
        for instance_id in range(1, self._next_id):
            if sizes[instance_id] < self.config.min_instance_voxels:
                continue
            observations = tuple(self._observations.get(instance_id, ()))
            n_obs = len(observations)
            score = float(np.mean([o.mask_score for o in observations])) if observations else 0.0
            value = mean_confidence[instance_id] / sizes[instance_id] * score * n_obs / (n_obs + 1.0)
            result.append(StoneInstance(
                id=instance_id, points=vmap.points[point_label == instance_id].copy(),
                voxels=unpack_keys(keys[labels == instance_id]), voxel_size_m=vmap.config.voxel_size_m,
                confidence=float(np.clip(value, 0.0, 1.0)), observations=observations))
        return result

    def to_ply(self, path: str | os.PathLike) -> str:
        """Write the map's raw points as binary PLY coloured by instance (terrain grey, unlabelled
        dark grey), atomically; returns the path."""
        from drystone.geometry.io import atomic_write_bytes

        vmap = self.voxel_map
        points = vmap.points
        labels = self._labels[vmap.point_voxels] if len(self._labels) else np.full(len(points), -1)
        colours = np.empty((len(points), 3), dtype=np.uint8)
        colours[labels == 0] = (150, 150, 150)
        colours[labels < 0] = (60, 60, 60)
        stone = labels >= 1
        colours[stone] = instance_colours(labels[stone])
        header = ("ply\nformat binary_little_endian 1.0\n"
                  f"element vertex {len(points)}\nproperty double x\nproperty double y\nproperty double z\n"
                  "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
        record = np.zeros(len(points), dtype=[("xyz", "<f8", 3), ("rgb", "u1", 3)])
        record["xyz"], record["rgb"] = points, colours
        return str(atomic_write_bytes(path, header.encode() + record.tobytes()))


def boundary_band(label_image: np.ndarray, width_px: int) -> np.ndarray:
    """(H, W) bool: pixels within ``width_px`` pixels (8-neighbourhood steps) of a pixel with a
    different label."""
    band = np.zeros(label_image.shape, dtype=bool)
    for axis in (0, 1):
        differs = np.diff(label_image, axis=axis) != 0
        if axis == 0:
            band[:-1] |= differs
            band[1:] |= differs
        else:
            band[:, :-1] |= differs
            band[:, 1:] |= differs
    for _ in range(width_px - 1):
        grown = band.copy()
        grown[1:] |= band[:-1]
        grown[:-1] |= band[1:]
        grown[:, 1:] |= grown[:, :-1].copy()
        grown[:, :-1] |= grown[:, 1:].copy()
        band = grown
    return band


def instance_colours(ids: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 distinct, saturated colours for instance ids (golden-ratio hue steps)."""
    ids = np.asarray(ids, dtype=np.int64)
    hue = (ids * 0.618033988749895) % 1.0
    h6 = hue * 6.0
    x = 1.0 - np.abs(h6 % 2.0 - 1.0)
    sector = np.floor(h6).astype(int) % 6
    rgb = np.zeros((len(ids), 3))
    table = [(1, 0, 2), (0, 1, 2), (2, 1, 0), (2, 0, 1), (0, 2, 1), (1, 2, 0)]  # which channel: 1 -> full, 0 -> x, 2 -> none
    for s, (r, g, b) in enumerate(table):
        pick = sector == s
        for channel, kind in enumerate((r, g, b)):
            rgb[pick, channel] = 1.0 if kind == 1 else (x[pick] if kind == 0 else 0.0)
    return (40 + 215 * rgb).astype(np.uint8)

"""Simulated site observations: the excavator's cabin camera and LiDARs looking at a pile, with truth.

Paper, "Mapping and segmentation": the machine maps its surroundings with a cabin-mounted and an
arm-mounted LiDAR and a cabin camera; "scans acquired between two input images were projected onto
the current image plane using LiDAR odometry estimates and the pre-calibrated camera-LiDAR
transformation". `observe_site` simulates that stream: the machine stands at several poses in
front of a simulated pile (`drystone.sim.piles`), and at each it takes 1-3 LiDAR sweeps (the arm
may move between them) and one camera image.

What is true and what is believed (the machine only knows the believed):

- the base pose: true for rendering and ray casting; believed = true x a small odometry error;
- joint angles and the mounts of the sensors on the body: known exactly (kinematic state);
- the camera-LiDAR extrinsics: calibrated with a configurable error (translation and rotation of
  exactly the configured size, a random direction, fixed for one `observe_site` call), so the
  believed camera pose = believed cabin-LiDAR pose x believed extrinsics;
- the machine's own body (`machine_boxes` of the kinematic state, in the believed frame) is given
  with every sweep, so its returns (truth -2) can be removed by whoever accumulates the scans.

The machine is a simple model of a walking excavator (HEAP, a Menzi Muck M545 class machine, see
`drystone/grasping/heap.toml`): oriented boxes for the four legs with wheels, the chassis, the
rotating upper carriage and cab, the boom, the dipper and the gripper. Base frame: origin on the
slew axis at ground level, x forward, z up. Sensor frames: LiDAR x forward, z up (azimuth about z,
elevation from the xy plane); camera OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drystone.errors import InputError
from drystone.geometry.camera import CameraIntrinsics
from drystone.geometry.transforms import (
    check_transform,
    make_transform,
    rotation_about_axis,
    transform_points,
)
from drystone.sim.camera import MACHINE_INSTANCE, CameraImage, RenderConfig, Renderer

_X, _Y, _Z = np.eye(3)
BODY_PARTS = ("leg_front_left", "leg_front_right", "leg_rear_left", "leg_rear_right", "wheel_front_left",
              "wheel_front_right", "wheel_rear_left", "wheel_rear_right", "chassis", "upper_carriage", "cab",
              "boom", "dipper", "gripper")
"""Names of the machine's boxes, in the order `machine_boxes` returns them."""
SENSORS = ("cabin_lidar", "arm_lidar")
"""The LiDARs a sweep can come from."""


@dataclass(frozen=True, kw_only=True)
class MachineConfig:
    """Body dimensions of the simulated excavator (approximate public figures of a 12 t walking
    excavator, the paper's HEAP; metres, base or slew frame: x forward, z up)."""

    leg_reach_m: tuple[float, float] = (1.7, 1.35)
    """Wheel centres at (+-x, +-y) from the slew axis."""
    wheel_half_extents_m: tuple[float, float, float] = (0.45, 0.2, 0.45)
    """Each wheel as a box (diameter 0.9 m)."""
    leg_half_width_m: float = 0.17
    """Half the width and height of a leg's box, from the chassis to its wheel."""
    chassis_half_extents_m: tuple[float, float, float] = (0.9, 0.75, 0.3)
    chassis_height_m: float = 1.1
    """Height of the chassis centre above the ground."""
    upper_half_extents_m: tuple[float, float, float] = (1.35, 1.1, 0.45)
    upper_centre_m: tuple[float, float, float] = (-0.35, 0.0, 1.85)
    """Centre of the upper carriage (engine, counterweight) in the slew frame."""
    cab_half_extents_m: tuple[float, float, float] = (0.55, 0.45, 0.6)
    cab_centre_m: tuple[float, float, float] = (0.35, 0.55, 2.85)
    """Centre of the cab in the slew frame (front left, as on most excavators)."""
    boom_pivot_m: tuple[float, float, float] = (0.9, -0.3, 2.0)
    """Boom foot in the slew frame."""
    boom_length_m: float = 4.2
    dipper_length_m: float = 2.6
    boom_half_section_m: tuple[float, float] = (0.18, 0.25)
    """Half the width (y) and depth of the boom's box."""
    dipper_half_section_m: tuple[float, float] = (0.14, 0.18)
    gripper_half_extents_m: tuple[float, float, float] = (0.2, 0.55, 0.4)
    """The gripper (rotator, palm and jaws) as one box hanging below the dipper tip, sized for jaws
    reaching 0.40 m below a 0.30 m palm, openings up to 1.3 m (heap.toml's jaws now reach 0.80 m;
    the perception figures in the README were measured with this box, which only occludes)."""
    cabin_lidar_m: tuple[float, float, float] = (0.9, 0.55, 3.55)
    """Cabin LiDAR position in the slew frame: on the roof, at the middle of the cab's front edge.
    Of its rays toward the ground 3-8 m ahead (within +-2 m, where `observe_site` puts the pile,
    cabin slewed as it slews it) the machine's body blocks 0.8 %; at the first mount, 35 cm behind
    the roof's front edge and 10 cm above it at (0.55, 0.1, 3.55), the roof blocked 87 %, and the
    cabin LiDAR gave about 1 % of the stone returns (the arm LiDAR the rest)."""
    cabin_lidar_pitch_deg: float = 10.0
    """Cabin LiDAR tilted down by this much (its FOV then reaches the ground in front)."""
    camera_in_lidar_m: tuple[float, float, float] = (0.1553, -0.15, -0.3608)
    """True position of the cabin camera in the cabin-LiDAR frame: below it, at the front of the
    cab (the model's cab is a solid box, so the camera sits just outside it), at (0.99, 0.4, 3.17)
    in the slew frame (where it was with the first LiDAR mount, to 0.02 mm)."""
    camera_pitch_deg: float = 28.0
    """The camera looks forward and down by this much (relative to the slew frame): at the ground
    about 6 m ahead, where the stones are (base 4-7 m from them, camera about 3.3 m up)."""
    camera_yaw_deg: float = 15.0
    """The camera looks this far left of the cabin's forward axis, away from the boom (which rises
    on the cab's right); the operator slews the cabin so that the camera faces the stones."""
    arm_lidar_along_dipper_m: float = 0.6
    """Arm LiDAR on the dipper, this far from the boom-dipper joint, looking forward and down."""
    arm_lidar_pitch_deg: float = 35.0


@dataclass(frozen=True, kw_only=True)
class MachineState:
    """The kinematic state of the excavator, the simulation's truth."""

    T_world_base: np.ndarray
    """(4, 4) base frame (on the slew axis at ground level, x forward, z up) in the world."""
    cabin_yaw_deg: float = 0.0
    """Slew of the upper carriage about the base z axis."""
    boom_deg: float = 30.0
    """Boom elevation above horizontal."""
    dipper_deg: float = -100.0
    """Dipper angle relative to the boom (negative folds it down towards the ground)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_world_base", check_transform(np.asarray(self.T_world_base, dtype=float),
                                                                 name="T_world_base").copy())
        for name in ("cabin_yaw_deg", "boom_deg", "dipper_deg"):
            if not np.isfinite(getattr(self, name)):
                raise InputError(f"{name} must be finite, got {getattr(self, name)}")


@dataclass(frozen=True, kw_only=True)
class SiteViewConfig:
    """Sensors, noise and the views of `observe_site`; the paper gives no figures, these follow the issue."""

    lidar_beams: int = 128
    """Beams (elevation steps) of each LiDAR (a 128-beam sensor of the OS0-128 class)."""
    lidar_azimuth_steps: int = 1024
    """Azimuth steps per sweep (1024 per turn, one of such sensors' modes)."""
    lidar_vertical_fov_deg: tuple[float, float] = (-45.0, 15.0)
    """Elevation range of the beams, from the sensor's xy plane."""
    cabin_lidar_azimuth_fov_deg: float = 360.0
    """Azimuth span of the cabin LiDAR, centred on its x axis (360: a full turn)."""
    arm_lidar_azimuth_fov_deg: float = 120.0
    """Azimuth span of the arm LiDAR (a forward sector)."""
    lidar_range_noise_m: float = 0.01
    """Standard deviation of the range error (issue: 1 cm)."""
    lidar_range_m: tuple[float, float] = (0.5, 40.0)
    """Returns closer or farther than this are dropped (LiDARs have a blind zone)."""
    camera: CameraIntrinsics = field(default_factory=lambda: CameraIntrinsics.from_fov(640, 480, 70.0))
    """Cabin camera intrinsics (issue: 640 x 480, hfov ~70 degrees)."""
    calibration_error_m: float = 0.01
    """Translation error of the believed camera-LiDAR extrinsics (issue: 0.01 m)."""
    calibration_error_deg: float = 0.3
    """Rotation error of the believed camera-LiDAR extrinsics (issue: 0.3 degrees)."""
    odometry_noise_m: float = 0.01
    """Standard deviation per axis of the believed base position error."""
    odometry_noise_deg: float = 0.1
    """Standard deviation per axis of the believed base rotation error."""
    base_distance_range_m: tuple[float, float] = (4.0, 7.0)
    """Distance of the slew axis from the pile centre (issue: 4-7 m)."""
    facing_jitter_deg: float = 15.0
    """The base faces the pile within +-this; the cabin slews within +-this too."""
    sweeps_per_view: tuple[int, int] = (2, 3)
    """LiDAR sweeps between two images, inclusive range (cabin, arm, cabin: the arm LiDAR, close
    above the stones, always gets its sweep in)."""
    arm_raised_fraction: float = 0.5
    """Share of sweeps with the arm raised in front of the cabin LiDAR (self-points); the others
    have the arm folded low and to the side of the view."""
    machine: MachineConfig = field(default_factory=MachineConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        if self.lidar_beams < 1 or self.lidar_azimuth_steps < 1:
            raise InputError(f"lidar_beams and lidar_azimuth_steps must be >= 1, got {self.lidar_beams}, "
                             f"{self.lidar_azimuth_steps}")
        low, high = self.lidar_vertical_fov_deg
        if not -90 <= low < high <= 90:
            raise InputError(f"lidar_vertical_fov_deg must be -90 <= low < high <= 90, got {self.lidar_vertical_fov_deg}")
        for name in ("cabin_lidar_azimuth_fov_deg", "arm_lidar_azimuth_fov_deg"):
            if not 0 < getattr(self, name) <= 360:
                raise InputError(f"{name} must lie in (0, 360], got {getattr(self, name)}")
        for name in ("lidar_range_noise_m", "calibration_error_m", "calibration_error_deg", "odometry_noise_m",
                     "odometry_noise_deg", "facing_jitter_deg"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.lidar_range_m[0] < self.lidar_range_m[1]:
            raise InputError(f"lidar_range_m must be 0 <= near < far, got {self.lidar_range_m}")
        if not 0 < self.base_distance_range_m[0] <= self.base_distance_range_m[1]:
            raise InputError(f"base_distance_range_m must be 0 < low <= high, got {self.base_distance_range_m}")
        if not 1 <= self.sweeps_per_view[0] <= self.sweeps_per_view[1]:
            raise InputError(f"sweeps_per_view must be 1 <= low <= high, got {self.sweeps_per_view}")
        if not 0 <= self.arm_raised_fraction <= 1:
            raise InputError(f"arm_raised_fraction must lie in [0, 1], got {self.arm_raised_fraction}")


@dataclass(frozen=True, kw_only=True, eq=False)
class LidarSweep:
    """One LiDAR sweep with its truth."""

    points_sensor: np.ndarray
    """(N, 3) float64, metres, returns in the (true) LiDAR frame, range noise included."""
    T_world_sensor: np.ndarray
    """(4, 4) the sensor pose AS THE MACHINE BELIEVES IT (odometry x extrinsics)."""
    truth_instance: np.ndarray
    """(N,) int32: stone index, -1 terrain, -2 the machine's own arm, legs or cabin."""
    self_boxes: list[tuple[np.ndarray, np.ndarray]]
    """The machine's body at this sweep from its kinematic state, believed world frame:
    [(T_world_box (4, 4), half_extents (3,)), ...] in `BODY_PARTS` order."""
    sensor: str = "cabin_lidar"
    """Which of SENSORS took it."""
    T_world_sensor_true: np.ndarray | None = None
    """(4, 4) the true sensor pose (simulation truth, for tests and metrics only)."""
    state: MachineState | None = None
    """The true kinematic state during the sweep (truth)."""

    def __post_init__(self) -> None:
        points = np.asarray(self.points_sensor, dtype=np.float64).reshape(-1, 3)
        truth = np.asarray(self.truth_instance, dtype=np.int32).ravel()
        if len(truth) != len(points):
            raise InputError(f"truth_instance must have one label per point, got {len(truth)} for {len(points)}")
        object.__setattr__(self, "points_sensor", points)
        object.__setattr__(self, "truth_instance", truth)
        object.__setattr__(self, "T_world_sensor", check_transform(self.T_world_sensor, name="T_world_sensor"))

    @property
    def points_world(self) -> np.ndarray:
        """(N, 3) the returns in the believed world frame."""
        return transform_points(self.T_world_sensor, self.points_sensor)


@dataclass(frozen=True, kw_only=True, eq=False)
class SiteFrame:
    """One camera image and the sweeps acquired since the previous image."""

    image: CameraImage
    """Rendered from the TRUE camera pose (``image.T_world_camera``)."""
    T_world_camera: np.ndarray
    """(4, 4) the camera pose AS BELIEVED (odometry x calibrated camera-LiDAR extrinsics, with the
    configured calibration error)."""
    sweeps: list[LidarSweep]
    """The LiDAR sweeps acquired since the previous image."""
    state: MachineState | None = None
    """The true kinematic state when the image was taken (truth)."""


# --- the machine's kinematics ----------------------------------------------------------------
def _slew(state: MachineState) -> np.ndarray:
    """T_base_slew: the upper carriage turned by the cabin yaw."""
    return make_transform(rotation_about_axis(_Z, np.radians(state.cabin_yaw_deg)))


def _arm_frames(state: MachineState, machine: MachineConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T_base_boom (at the boom foot, x along the boom), T_base_dipper (at the boom tip, x along
    the dipper) and the dipper tip position in the base frame."""
    slew = _slew(state)
    # Pitch about -y turns x upwards: elevation angles are positive up.
    boom = slew @ make_transform(rotation_about_axis(-_Y, np.radians(state.boom_deg)), machine.boom_pivot_m)
    dipper = boom @ make_transform(rotation_about_axis(-_Y, np.radians(state.dipper_deg)), [machine.boom_length_m, 0.0, 0.0])
    tip = transform_points(dipper, np.array([[machine.dipper_length_m, 0.0, 0.0]]))[0]
    return boom, dipper, tip


def machine_boxes(state: MachineState, machine: MachineConfig = MachineConfig(), *,
                  T_world_base: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The machine's body as oriented boxes [(T_world_box (4, 4), half_extents (3,))] in
    `BODY_PARTS` order, in the world frame of ``T_world_base`` (default: the state's own)."""
    T_world_base = state.T_world_base if T_world_base is None else check_transform(T_world_base, name="T_world_base")
    boxes: list[tuple[np.ndarray, np.ndarray]] = []
    lx, ly = machine.leg_reach_m
    wheel = np.array(machine.wheel_half_extents_m)
    chassis_corner_z = machine.chassis_height_m
    legs, wheels = [], []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        wheel_centre = np.array([sx * lx, sy * ly, wheel[2]])
        root = np.array([sx * 0.6 * machine.chassis_half_extents_m[0], sy * 0.6 * machine.chassis_half_extents_m[1],
                         chassis_corner_z])
        axis = wheel_centre - root
        length = float(np.linalg.norm(axis))
        x = axis / length
        y = np.cross(_Z, x)
        y /= np.linalg.norm(y)
        R = np.column_stack([x, y, np.cross(x, y)])
        legs.append((make_transform(R, 0.5 * (root + wheel_centre)),
                     np.array([0.5 * length, machine.leg_half_width_m, machine.leg_half_width_m])))
        wheels.append((make_transform(None, wheel_centre), wheel))
    boxes += legs + wheels
    boxes.append((make_transform(None, [0.0, 0.0, machine.chassis_height_m]), np.array(machine.chassis_half_extents_m)))
    slew = _slew(state)
    boxes.append((slew @ make_transform(None, machine.upper_centre_m), np.array(machine.upper_half_extents_m)))
    boxes.append((slew @ make_transform(None, machine.cab_centre_m), np.array(machine.cab_half_extents_m)))
    boom, dipper, tip = _arm_frames(state, machine)
    boxes.append((boom @ make_transform(None, [0.5 * machine.boom_length_m, 0.0, 0.0]),
                  np.array([0.5 * machine.boom_length_m, *machine.boom_half_section_m])))
    boxes.append((dipper @ make_transform(None, [0.5 * machine.dipper_length_m, 0.0, 0.0]),
                  np.array([0.5 * machine.dipper_length_m, *machine.dipper_half_section_m])))
    gripper = np.array(machine.gripper_half_extents_m)
    boxes.append((make_transform(slew[:3, :3], tip - np.array([0.0, 0.0, gripper[2]])), gripper))  # hangs plumb
    return [(T_world_base @ T, h.astype(float)) for T, h in boxes]


def box_mesh(T_world_box: np.ndarray, half_extents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An oriented box as a closed, outward-wound triangle mesh (8 vertices, 12 faces), world frame."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int64)
    return transform_points(T_world_box, corners * np.asarray(half_extents, dtype=float)), faces


def machine_meshes(state: MachineState, machine: MachineConfig = MachineConfig()) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """The machine's true body as meshes with instance id -2, for `drystone.sim.camera.Renderer`."""
    return [(*box_mesh(T, h), MACHINE_INSTANCE) for T, h in machine_boxes(state, machine)]


def T_base_sensor(state: MachineState, sensor: str, machine: MachineConfig = MachineConfig()) -> np.ndarray:
    """The LiDAR frame (x forward, z up) of ``sensor`` in the base frame, from the kinematic state."""
    if sensor == "cabin_lidar":
        return _slew(state) @ make_transform(rotation_about_axis(_Y, np.radians(machine.cabin_lidar_pitch_deg)),
                                             machine.cabin_lidar_m)
    if sensor == "arm_lidar":
        _, dipper, _ = _arm_frames(state, machine)
        # On the dipper, levelled in its vertical plane, then pitched down to look ahead of the gripper.
        position = transform_points(dipper, np.array([[machine.arm_lidar_along_dipper_m, 0.0, machine.dipper_half_section_m[1] + 0.1]]))[0]
        level = _slew(state)[:3, :3] @ rotation_about_axis(_Y, np.radians(machine.arm_lidar_pitch_deg))
        return make_transform(level, position)
    raise InputError(f"sensor must be one of {SENSORS}, got {sensor!r}")


def T_lidar_camera_true(machine: MachineConfig = MachineConfig()) -> np.ndarray:
    """The true camera frame (OpenCV) in the cabin-LiDAR frame."""
    # OpenCV axes in a forward-looking frame (x forward, z up): camera x = -y, y = -z, z = x.
    R_forward_camera = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    pitch = rotation_about_axis(_Y, np.radians(machine.camera_pitch_deg - machine.cabin_lidar_pitch_deg))
    yaw = rotation_about_axis(_Z, np.radians(machine.camera_yaw_deg))
    return make_transform(yaw @ pitch @ R_forward_camera, machine.camera_in_lidar_m)


def lidar_directions(config: SiteViewConfig, sensor: str) -> np.ndarray:
    """(beams * steps, 3) unit ray directions in the LiDAR frame: elevation rows, azimuth columns."""
    fov = config.cabin_lidar_azimuth_fov_deg if sensor == "cabin_lidar" else config.arm_lidar_azimuth_fov_deg
    elevation = np.radians(np.linspace(*config.lidar_vertical_fov_deg, config.lidar_beams))
    half = np.radians(fov) / 2.0
    # A full turn has no repeated end column; a sector includes both edges.
    azimuth = (np.linspace(-half, half, config.lidar_azimuth_steps, endpoint=fov < 360.0))
    el, az = np.meshgrid(elevation, azimuth, indexing="ij")
    return np.column_stack([(np.cos(el) * np.cos(az)).ravel(), (np.cos(el) * np.sin(az)).ravel(), np.sin(el).ravel()])


def cast_sweep(meshes: list[tuple[np.ndarray, np.ndarray, int]], T_world_sensor: np.ndarray, directions_sensor: np.ndarray, *,
               rng: np.random.Generator, range_noise_m: float, range_m: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """First returns of rays ``directions_sensor`` from the sensor at ``T_world_sensor`` (true) against
    world ``meshes`` [(V, F, instance)]: (points_sensor (N, 3) with range noise, instance (N,) int32)."""
    import trimesh

    if not trimesh.ray.has_embree:
        raise ImportError("the simulated LiDAR casts rays with Embree, which is missing: pip install embreex")
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    vertices, faces, owner, offset = [], [], [], 0
    for v, f, instance in meshes:
        vertices.append(np.asarray(v, dtype=float))
        faces.append(np.asarray(f, dtype=np.int64) + offset)
        owner.append(np.full(len(f), instance, dtype=np.int32))
        offset += len(v)
    scene = trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
    face_owner = np.concatenate(owner)
    T = check_transform(T_world_sensor, name="T_world_sensor")
    directions_world = directions_sensor @ T[:3, :3].T
    origins = np.broadcast_to(T[:3, 3], directions_world.shape)
    tri, ray, location = RayMeshIntersector(scene).intersects_id(origins, directions_world, multiple_hits=False,
                                                                 return_locations=True)
    ranges = np.einsum("ni,ni->n", location - T[:3, 3], directions_world[ray])
    keep = (ranges >= range_m[0]) & (ranges <= range_m[1])
    tri, ray, ranges = tri[keep], ray[keep], ranges[keep]
    noisy = ranges + rng.normal(0.0, range_noise_m, size=len(ranges))
    return noisy[:, None] * directions_sensor[ray], face_owner[tri]


def small_transform(rng: np.random.Generator, translation_m: float, rotation_deg: float, *, exact: bool) -> np.ndarray:
    """A random rigid error: with ``exact``, a translation of length ``translation_m`` and a rotation of
    angle ``rotation_deg`` about random directions; else Gaussian with those standard deviations per axis."""
    if exact:
        t = rng.normal(size=3)
        t *= translation_m / np.linalg.norm(t)
        axis = rng.normal(size=3)
        R = rotation_about_axis(axis, np.radians(rotation_deg))
    else:
        t = rng.normal(0.0, translation_m, size=3)
        rotvec = np.radians(rng.normal(0.0, rotation_deg, size=3))
        angle = float(np.linalg.norm(rotvec))
        R = rotation_about_axis(rotvec, angle) if angle > 0 else np.eye(3)
    return make_transform(R, t)


def observe_site(pile, *, n_views: int, seed: int, config: SiteViewConfig = SiteViewConfig()) -> list[SiteFrame]:
    """The machine at ``n_views`` poses in front of ``pile`` (a `SimulatedPile`), each giving 1-3
    LiDAR sweeps and one camera image, all with the truth; the same for the same seed.

    Base poses: the slew axis ``config.base_distance_range_m`` from the pile centre, spread over a
    half circle on one side of it, facing the pile. Per view, the sweeps are cabin LiDAR, arm
    LiDAR, cabin LiDAR (as many as drawn), the arm moving between them (raised in front of the
    cabin for ``config.arm_raised_fraction`` of them); the image is taken with the arm where the
    last sweep left it. Every sweep and image draws its own odometry error. The sun and the
    calibration error are fixed for the whole call. About 1 s CPU a view at the defaults
    (640 x 480 image, 64 x 1024 sweeps).
    """
    if isinstance(n_views, bool) or not isinstance(n_views, (int, np.integer)) or n_views < 1:
        raise InputError(f"n_views must be a positive integer, got {n_views!r}")
    if not isinstance(config, SiteViewConfig):
        raise InputError(f"config must be a SiteViewConfig, got {type(config).__name__}")
    from dataclasses import replace

    from drystone.sim.piles import terrain_height

    rng = np.random.default_rng(seed)
    machine = config.machine
    # Fixed for the call: the sun (one time of day) and the calibration of the camera-LiDAR extrinsics.
    render_config = config.render
    if render_config.sun_direction is None:
        elevation = np.radians(rng.uniform(*render_config.sun_elevation_deg_range))
        azimuth = rng.uniform(0.0, 2 * np.pi)
        render_config = replace(render_config, sun_direction=(float(np.cos(elevation) * np.cos(azimuth)),
                                                              float(np.cos(elevation) * np.sin(azimuth)), float(np.sin(elevation))))
    T_lidar_camera = T_lidar_camera_true(machine)
    T_lidar_camera_believed = T_lidar_camera @ small_transform(rng, config.calibration_error_m, config.calibration_error_deg,
                                                               exact=True)
    centre = pile.centre_m
    pile_meshes = pile.meshes()
    approach = rng.uniform(0.0, 2 * np.pi)
    frames = []
    for view in range(n_views):
        bearing = approach + (np.pi * (view / max(n_views - 1, 1) - 0.5) if n_views > 1 else 0.0) + rng.normal(0.0, 0.1)
        distance = rng.uniform(*config.base_distance_range_m)
        xy = centre[:2] + distance * np.array([np.cos(bearing), np.sin(bearing)])
        z = float(terrain_height(pile, xy[None])[0])
        yaw = bearing + np.pi + np.radians(rng.uniform(-config.facing_jitter_deg, config.facing_jitter_deg))
        T_world_base = make_transform(rotation_about_axis(_Z, yaw), [xy[0], xy[1], z])
        # slewed so that the camera (turned camera_yaw_deg left of the cabin) faces the pile
        cabin_yaw = -machine.camera_yaw_deg + rng.uniform(-config.facing_jitter_deg, config.facing_jitter_deg)
        sweeps = []
        n_sweeps = int(rng.integers(config.sweeps_per_view[0], config.sweeps_per_view[1] + 1))
        for index in range(n_sweeps):
            state = _arm_pose(rng, T_world_base, cabin_yaw, raised=rng.uniform() < config.arm_raised_fraction)
            sensor = "arm_lidar" if index == 1 else "cabin_lidar"
            T_world_base_believed = T_world_base @ small_transform(rng, config.odometry_noise_m, config.odometry_noise_deg,
                                                                   exact=False)
            T_base_lidar = T_base_sensor(state, sensor, machine)
            points, truth = cast_sweep(pile_meshes + machine_meshes(state, machine), T_world_base @ T_base_lidar,
                                       lidar_directions(config, sensor), rng=rng, range_noise_m=config.lidar_range_noise_m,
                                       range_m=config.lidar_range_m)
            sweeps.append(LidarSweep(points_sensor=points, T_world_sensor=T_world_base_believed @ T_base_lidar,
                                     truth_instance=truth,
                                     self_boxes=machine_boxes(state, machine, T_world_base=T_world_base_believed),
                                     sensor=sensor, T_world_sensor_true=T_world_base @ T_base_lidar, state=state))
        # The image is taken with the arm where the last sweep left it.
        state = sweeps[-1].state
        T_world_base_believed = T_world_base @ small_transform(rng, config.odometry_noise_m, config.odometry_noise_deg,
                                                               exact=False)
        T_base_lidar = T_base_sensor(state, "cabin_lidar", machine)
        T_world_camera_true = T_world_base @ T_base_lidar @ T_lidar_camera
        T_world_camera_believed = T_world_base_believed @ T_base_lidar @ T_lidar_camera_believed
        renderer = Renderer(pile, extra_meshes=machine_meshes(state, machine), config=render_config)
        image = renderer.render(T_world_camera_true, config.camera, rng=rng)
        frames.append(SiteFrame(image=image, T_world_camera=T_world_camera_believed, sweeps=sweeps, state=state))
    return frames


def machine_view(pile, rng: np.random.Generator, *, config: SiteViewConfig = SiteViewConfig()
                 ) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray, int]]]:
    """A random true cabin-camera pose of the machine standing in front of ``pile`` and the
    machine's meshes (instance -2) for `drystone.sim.camera.Renderer`: the base
    ``config.base_distance_range_m`` from the pile centre facing it, the arm raised or lowered."""
    from drystone.sim.piles import terrain_height

    centre = pile.centre_m
    bearing = rng.uniform(0.0, 2 * np.pi)
    xy = centre[:2] + rng.uniform(*config.base_distance_range_m) * np.array([np.cos(bearing), np.sin(bearing)])
    yaw = bearing + np.pi + np.radians(rng.uniform(-config.facing_jitter_deg, config.facing_jitter_deg))
    T_world_base = make_transform(rotation_about_axis(_Z, yaw), [xy[0], xy[1], float(terrain_height(pile, xy[None])[0])])
    state = _arm_pose(rng, T_world_base, rng.uniform(-config.facing_jitter_deg, config.facing_jitter_deg),
                      raised=rng.uniform() < config.arm_raised_fraction)
    T_world_camera = T_world_base @ T_base_sensor(state, "cabin_lidar", config.machine) @ T_lidar_camera_true(config.machine)
    return T_world_camera, machine_meshes(state, config.machine)


def _arm_pose(rng: np.random.Generator, T_world_base: np.ndarray, cabin_yaw_deg: float, *, raised: bool) -> MachineState:
    """A random arm pose: raised in front of the cabin (boom up, dipper hanging ahead: in the
    LiDAR's and partly the camera's view) or lowered, dipper folded in."""
    if raised:
        return MachineState(T_world_base=T_world_base, cabin_yaw_deg=cabin_yaw_deg, boom_deg=rng.uniform(20.0, 45.0),
                            dipper_deg=rng.uniform(-110.0, -70.0))
    return MachineState(T_world_base=T_world_base, cabin_yaw_deg=cabin_yaw_deg, boom_deg=rng.uniform(-5.0, 10.0),
                        dipper_deg=rng.uniform(-150.0, -120.0))


__all__ = [
    "BODY_PARTS",
    "SENSORS",
    "LidarSweep",
    "MachineConfig",
    "MachineState",
    "SiteFrame",
    "SiteViewConfig",
    "T_base_sensor",
    "T_lidar_camera_true",
    "box_mesh",
    "cast_sweep",
    "lidar_directions",
    "machine_boxes",
    "machine_meshes",
    "machine_view",
    "observe_site",
    "small_transform",
]

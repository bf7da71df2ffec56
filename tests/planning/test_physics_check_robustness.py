"""The robustness check: placements released under sampled execution error."""

import numpy as np
import pytest
import trimesh

from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.planning.physics_check import ConvexPartsCache, RobustnessConfig, release_check, release_world
from drystone.planning.scene import Scene
from drystone.sim.execution import ExecutionErrorConfig
from drystone.stones.digitize import stone_from_mesh


@pytest.fixture(scope="module")
def setting():
    mesh = trimesh.creation.box(extents=[0.6, 0.5, 0.3])
    box = stone_from_mesh(mesh.vertices, mesh.faces, stone_id="box").stone
    ground = Scene.flat_ground((-2.0, -3.0), (6.0, 3.0))
    parts = ConvexPartsCache()
    config = RobustnessConfig(releases=4, max_failures=3)  # every release dropped: failures are counted to 4
    return dict(box=box, ground=ground, parts=parts, config=config,
                world=release_world(ground, parts, config=config))


def _on_its_edge(x_m: float) -> np.ndarray:
    """The 0.6 x 0.3 box turned about its 0.5 m axis until the diagonal of its 0.6 x 0.3 face is
    vertical: balanced on one edge, the centroid 0.335 m straight above it."""
    theta = -np.arctan(2.0)  # tan(theta) = -0.3 / 0.15: the corner (-0.3, -0.15) comes straight below
    return make_transform(rotation_about_axis(np.array([0.0, 1.0, 0.0]), theta), [x_m, 0.0, np.hypot(0.3, 0.15) + 1e-3])


def test_a_box_flat_on_the_ground_passes_every_release(setting):
    flat = make_transform(np.eye(3), [2.0, 0.0, 0.15])
    failures = release_check(setting["world"], setting["ground"], [setting["box"]], np.zeros(1, dtype=np.int64), flat[None],
                             setting["parts"], rng=np.random.default_rng(0), config=setting["config"])
    assert failures.tolist() == [0]


def test_a_box_balanced_on_an_edge_falls_under_release_error(setting):
    """Exactly released it is in (unstable) equilibrium; a few degrees off, it topples onto a face."""
    failures = release_check(setting["world"], setting["ground"], [setting["box"]], np.zeros(1, dtype=np.int64),
                             _on_its_edge(2.0)[None], setting["parts"], rng=np.random.default_rng(0), config=setting["config"])
    assert failures.tolist() == [4]


def test_a_placement_that_passed_near_a_spot_where_one_fell_is_released_again_to_confirm(setting):
    """The edge-balanced box fails every release. With one first release and one failure allowed
    it passes the first stage; near a spot in confirm_at its confirming releases count too: it
    fails the first of them, a second failure, which rejects it (2; two allowed: 3; three: all
    three confirming releases, 4); far from every such spot, or with no failure allowed (rejected
    at once), it is not released again (1)."""
    box, edge = setting["box"], _on_its_edge(2.0)[None]
    near, far = ((2.1, 0.0, 0.3),), ((3.0, 0.0, 0.3),)
    for max_failures, spots, expected in ((1, near, 2), (2, near, 3), (3, near, 4), (1, far, 1), (1, (), 1), (0, near, 1)):
        config = RobustnessConfig(releases=1, confirm_releases=3, max_failures=max_failures, confirm_at=spots)
        failures = release_check(setting["world"], setting["ground"], [box], np.zeros(1, dtype=np.int64), edge,
                                 setting["parts"], rng=np.random.default_rng(0), config=config)
        assert failures.tolist() == [expected], (max_failures, spots)


def test_a_box_perched_on_the_corner_of_another_falls_and_one_resting_on_it_does_not(setting):
    """A box half overhanging the edge of a placed box, its centroid above that edge, tips off
    under release error; the same box resting squarely on the placed box stays."""
    box = setting["box"]
    below = make_transform(np.eye(3), [2.0, 0.0, 0.15])
    scene = setting["ground"].with_stone(box, below)
    world = release_world(scene, setting["parts"], config=setting["config"])
    poses = np.array([make_transform(np.eye(3), [2.3, 0.0, 0.45 + 1e-3]),  # centroid over the edge at x = 2.3
                      make_transform(np.eye(3), [2.0, 0.0, 0.45 + 1e-3])])
    failures = release_check(world, scene, [box], np.zeros(2, dtype=np.int64), poses, setting["parts"],
                             rng=np.random.default_rng(1), config=setting["config"])
    assert failures[0] >= 3 and failures[1] == 0


def test_a_rejected_placement_is_released_no_more_and_the_verdicts_do_not_change(setting):
    """With no failure allowed, the first failed release decides: the edge-balanced box is
    released once (1 failure) where all four releases fail. The errors are sampled before any
    drop, so on the perched and resting boxes the verdicts equal those of dropping every release."""
    box = setting["box"]
    early = RobustnessConfig(releases=4, max_failures=0)
    edge = release_check(release_world(setting["ground"], setting["parts"], config=early), setting["ground"], [box],
                         np.zeros(1, dtype=np.int64), _on_its_edge(2.0)[None], setting["parts"],
                         rng=np.random.default_rng(0), config=early)
    assert edge.tolist() == [1]
    scene = setting["ground"].with_stone(box, make_transform(np.eye(3), [2.0, 0.0, 0.15]))
    poses = np.array([make_transform(np.eye(3), [x, 0.0, 0.45 + 1e-3]) for x in (2.3, 2.28, 2.25, 2.2, 2.0)])
    counted = {}
    for name, config in (("all", setting["config"]), ("early", early)):
        world = release_world(scene, setting["parts"], config=config)
        counted[name] = release_check(world, scene, [box], np.zeros(len(poses), dtype=np.int64), poses, setting["parts"],
                                      rng=np.random.default_rng(3), config=config)
    assert (counted["all"] > 1).any() and counted["all"][-1] == 0  # some fail repeatedly, the centred one never
    assert np.all(counted["early"] <= 1)
    assert ((counted["all"] > 0) == (counted["early"] > 0)).all()


def test_releases_back_off_clear_of_the_scene(setting):
    """A release error that would sink the stone into the ground is backed off upward first: the
    box flat on the ground, with a large downward error, still passes."""
    config = RobustnessConfig(releases=3, execution=ExecutionErrorConfig(position_sigma_m=0.0, vertical_sigma_m=0.05,
                                                                         rotation_sigma_deg=0.0))
    world = release_world(setting["ground"], setting["parts"], config=config)
    sunk = make_transform(np.eye(3), [2.0, 0.0, 0.10])  # 5 cm in the ground as planned
    failures = release_check(world, setting["ground"], [setting["box"]], np.zeros(1, dtype=np.int64), sunk[None],
                             setting["parts"], rng=np.random.default_rng(2), config=config)
    assert failures.tolist() == [0]


def test_no_releases_means_no_check_and_bad_settings_are_refused(setting):
    none = release_check(setting["world"], setting["ground"], [setting["box"]], np.zeros(1, dtype=np.int64),
                         _on_its_edge(2.0)[None], setting["parts"], rng=np.random.default_rng(0),
                         config=RobustnessConfig(releases=0))
    assert none.tolist() == [0]
    with pytest.raises(ValueError, match="releases"):
        RobustnessConfig(releases=-1)
    with pytest.raises(ValueError, match="confirm_releases"):
        RobustnessConfig(confirm_releases=-1)
    with pytest.raises(ValueError, match="confirm_at"):
        RobustnessConfig(confirm_at=((0.0, 1.0),))
    with pytest.raises(ValueError, match="fail_distance_m"):
        RobustnessConfig(fail_distance_m=0.0)
    with pytest.raises(ValueError, match="T_world_stone"):
        release_check(setting["world"], setting["ground"], [setting["box"]], np.zeros(1, dtype=np.int64), np.eye(4),
                      setting["parts"], rng=np.random.default_rng(0))

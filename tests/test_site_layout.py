"""Site layouts: shapes, zones / bench ranges, clutter counts and mix, keep-outs, passage width,
feasibility checked (a blocked layout is flagged), the repair strategy, ORCA edges.

Everything comes from one compiled batch generator (6 layouts, params vmapped) on a 0.25 m grid;
each batch below reuses that compilation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import site_layout as sl
from jaxnav import geometry as geo
from jaxnav import maps, orca
from jaxnav.occupancy import cell_centers

CONFIG = sl.SiteLayoutConfig(grid_resolution=0.25)  # same config as tests/test_render.py: shared compile
BATCH = 6

# Module-level jitted helpers: each compiles once for the whole file.
check = jax.jit(lambda layout: sl.check_feasibility(layout, None, CONFIG))
occupancy = jax.jit(lambda layout: sl.layout_occupancy(layout, CONFIG))
occupied_without_low = jax.jit(lambda layout: sl.layout_occupied(layout, CONFIG, include_low=False))
traversable = jax.jit(maps.traversable)
clearances = jax.jit(jax.vmap(geo.signed_distance, (None, 0)))
obstacle_edges = jax.jit(sl.layout_obstacle_edges)


def host(tree):
    return jax.tree.map(np.asarray, jax.device_get(tree))


@pytest.fixture(scope="module")
def varied():
    """Six layouts from six different params (vmapped over params and keys)."""
    params = [
        sl.make_params(),
        sl.make_params(num_zones=1, num_tall=0, num_low=0),
        sl.make_params(num_zones=6, num_tall=10, tall_mix=[0, 0, 0, 1, 0], num_low=3, low_mix=[0, 0, 0, 0, 1]),
        sl.make_params(area_size=[30, 20], num_zones=3, zone_spacing=4, bench_distance_min=12, bench_distance_max=12),
        sl.make_params(num_tall=30, num_low=34, passage_width=1.3),
        sl.make_params(num_zones=5, num_tall=12, num_low=40),
    ]
    layouts = sl.generate_layouts(jax.random.PRNGKey(7), BATCH, sl.stack_params(params), CONFIG, True, True)
    return host(layouts), [host(p) for p in params]


@pytest.fixture(scope="module")
def hard():
    """Dense clutter allowed to touch the access points in a small area: raw draws often blocked."""
    base = dict(
        area_size=[20, 15],
        passage_width=0.0,
        num_tall=30,
        num_low=34,
        bench_distance_min=8,
        bench_distance_max=10,
        num_zones=3,
        access_clearance=0.0,
        work_strip_clearance=0.0,
    )
    params = [sl.make_params(**base, robot_radius=r) for r in (0.6, 0.8, 1.0, 1.2, 1.4)]
    params.append(sl.make_params(**base, robot_radius=6.0))  # cannot fit anywhere: must be flagged
    layouts = sl.generate_layouts(jax.random.PRNGKey(0), BATCH, sl.stack_params(params), CONFIG, True, True)
    return host(layouts), [host(p) for p in params]


@pytest.mark.slow
def test_config_supports_64_primitives_and_shapes(varied):
    layouts, _ = varied
    n = CONFIG.num_objects
    assert n >= 64 and sl.DEFAULT_CONFIG.num_objects >= 64
    z = CONFIG.max_zones
    assert layouts.zone_centers.shape == (BATCH, z, 2) and layouts.zone_access.shape == (BATCH, z, 2)
    assert layouts.objects.center.shape == (BATCH, n, 2)
    c = layouts.clutter
    segments, boxes, circles = (len(CONFIG.group_objects(g)) for g in ("segment", "box", "circle"))
    assert c.segment_start.shape == (BATCH, 5 + segments, 2) and layouts.segment_kind.shape == (BATCH, 5 + segments)
    assert c.box_center.shape == (BATCH, 1 + boxes, 2) and layouts.box_height.shape == (BATCH, 1 + boxes)
    assert c.circle_center.shape == (BATCH, circles, 2)
    assert layouts.feasible.shape == (BATCH,) and layouts.zone_reachable.shape == (BATCH, z)


def test_zones_and_bench_within_ranges(varied):
    layouts, params = varied
    for i, p in enumerate(params):
        mask = layouts.zone_mask[i]
        assert mask.sum() == int(p.num_zones)
        zones = layouts.zone_centers[i][mask]
        if len(zones) > 1:  # sequential along the wall, zone_spacing apart
            np.testing.assert_allclose(np.linalg.norm(np.diff(zones, axis=0), axis=1), p.zone_spacing, atol=1e-4)
        wall = np.stack([layouts.formwork_start[i], layouts.formwork_end[i]])
        depth = [float(geo.point_segment_distance(jnp.asarray(z_), *jnp.asarray(wall))) for z_ in zones]
        np.testing.assert_allclose(depth, p.zone_depth, atol=1e-4)
        d = float(jax.tree.map(lambda x: x[i], layouts).bench_distance)
        assert p.bench_distance_min - 1e-3 <= d <= p.bench_distance_max + 1e-3, (i, d)
        area = layouts.area_size[i]
        for point in np.concatenate([zones, layouts.zone_access[i][mask], layouts.bench_access[i][None]]):
            assert np.all(point > 0) and np.all(point < area)


def test_clutter_counts_and_mix_respect_params(varied):
    layouts, params = varied
    obj = layouts.objects
    tall, placed, requested = obj.tall, obj.mask, obj.requested
    for i, p in enumerate(params):
        tall_slots = np.dot(CONFIG.tall_slots, p.tall_mix > 0)  # slots of kinds the mix allows
        low_slots = np.dot(CONFIG.low_slots, p.low_mix > 0)
        assert (requested[i] & tall[i]).sum() == min(int(p.num_tall), tall_slots)
        assert (requested[i] & ~tall[i]).sum() == min(int(p.num_low), low_slots)
        assert not np.any(placed[i] & ~requested[i])
        assert (placed[i] & tall[i]).sum() <= int(p.num_tall) and (placed[i] & ~tall[i]).sum() <= int(p.num_low)
    # Uncrowded defaults: everything requested is placed.
    assert placed[0].sum() == 48 and placed[1].sum() == 0
    # A one-kind mix only ever uses that kind, capped by its slots (6 stacks, 3 cables).
    kinds = obj.kind[2][placed[2]]
    assert set(kinds.tolist()) <= {sl.Kind.STACK, sl.Kind.CABLE}
    assert (kinds == sl.Kind.STACK).sum() == 6 and (kinds == sl.Kind.CABLE).sum() == 3
    # Heights: low objects 0.08-0.5 m, tall ones taller.
    h = obj.height[placed]
    assert np.all(h[~tall[placed]] >= 0.08) and np.all(h[~tall[placed]] <= sl.LOW_MAX_HEIGHT)
    assert np.all(h[tall[placed]] >= 0.6)
    kind_of_slot, height_of_slot, low = host(sl.primitive_attributes(jax.tree.map(lambda x: x[0], layouts)))
    assert np.all(height_of_slot[low] <= sl.LOW_MAX_HEIGHT) and kind_of_slot[0] == sl.Kind.WALL


def _object_clutter(layout):
    """The layout's clutter with walls, formwork and bench masked out."""
    c = layout.clutter
    return c.replace(
        segment_mask=c.segment_mask & (layout.segment_kind >= sl.Kind.LADDER),
        box_mask=c.box_mask & (layout.box_kind >= sl.Kind.LADDER),
    )


@jax.jit
def pairwise_gaps(objects):
    """Exact gaps (N, N) between every pair of object slots of a batch of layouts' objects."""
    groups = np.array([sl.OBJECT_KINDS[k].group for k in CONFIG.object_spec_index])

    def one(obj):
        half, rho = sl._core(obj.size, groups)
        return sl._rounded_gap(
            obj.center[:, None], half[:, None], obj.angle[:, None], rho[:, None], obj.center, half, obj.angle, rho
        )

    return jax.vmap(one)(objects)


def test_objects_keep_clear_of_access_points_and_passages(varied):
    layouts, params = varied
    distances = jax.jit(jax.vmap(jax.vmap(geo.signed_distance, (None, 0)), (0, 0)))
    points = np.concatenate([layouts.zone_access, layouts.zone_centers, layouts.bench_access[:, None]], axis=1)
    d = np.asarray(distances(_object_clutter(layouts), jnp.asarray(points)))
    active = np.concatenate([layouts.zone_mask, layouts.zone_mask, np.ones((BATCH, 1), bool)], axis=1)
    gaps = np.array(pairwise_gaps(layouts.objects))
    for i, p in enumerate(params):
        assert np.all(d[i][active[i]] >= p.access_clearance - 1e-3), (i, d[i][active[i]].min())
        placed = layouts.objects.mask[i]
        if placed.sum() > 1:  # pairwise exact gaps between placed objects are at least the passage width
            g = gaps[i][np.ix_(placed, placed)]
            np.fill_diagonal(g, np.inf)
            assert g.min() >= p.passage_width - 1e-3, (i, g.min())


def test_generated_layouts_keep_a_feasible_path(varied):
    layouts, _ = varied
    assert layouts.feasible.all()
    assert np.array_equal(layouts.zone_reachable, layouts.zone_mask)
    assert np.all(layouts.attempts == 1) and np.all(layouts.thinning_rounds == 0)  # feasible as drawn


def test_feasibility_check_is_real(varied):
    """The inflated grid's traversable cells are truly clear, and the flood fill agrees with scipy."""
    from scipy import ndimage

    layouts, params = varied
    layout = jax.tree.map(lambda x: x[4], layouts)
    radius = float(params[4].robot_radius)
    occupied = np.asarray(occupancy(layout).occupied)
    free = np.asarray(traversable(occupied, CONFIG.grid_resolution, radius))
    centres = np.asarray(cell_centers(CONFIG.grid_shape, CONFIG.grid_resolution, CONFIG.grid_origin)).reshape(-1, 2)
    clearance = np.asarray(clearances(layout.clutter, jnp.asarray(centres))).reshape(free.shape)
    res = CONFIG.grid_resolution  # the grid's view is exact to within a cell, either way
    assert clearance[free].min() > radius - res / 2
    assert np.all(free[clearance > radius + res])
    labels, _ = ndimage.label(free)
    row, col, _ = maps.point_cell(layout.bench_access, CONFIG.grid_origin, CONFIG.grid_resolution, CONFIG.grid_shape)
    component = labels == labels[int(row), int(col)]
    z_row, z_col, _ = maps.point_cell(layout.zone_access, CONFIG.grid_origin, CONFIG.grid_resolution, CONFIG.grid_shape)
    reached = component[np.asarray(z_row), np.asarray(z_col)] & layout.zone_mask
    assert np.array_equal(reached, layout.zone_reachable)


def test_blocked_layout_is_flagged_infeasible(varied):
    layouts, params = varied
    layout = jax.tree.map(jnp.asarray, jax.tree.map(lambda x: x[0], layouts))
    obj = layout.objects
    slot = int(np.flatnonzero(np.asarray(obj.kind) == sl.Kind.STACK)[0])
    # A stack turned into a long thin barrier across the whole area between the bench and the zones.
    middle = 0.5 * (layout.bench_access + layout.zone_access[0])
    towards = layout.zone_access[0] - layout.bench_access
    barrier = obj.replace(
        center=obj.center.at[slot].set(middle),
        size=obj.size.at[slot].set(jnp.array([0.1, 80.0])),
        angle=obj.angle.at[slot].set(jnp.arctan2(towards[1], towards[0])),
        mask=obj.mask.at[slot].set(True),
    )
    feasible, reached = check(layout)
    assert bool(feasible)
    parts = {name: getattr(layout, name) for name in sl._PART_FIELDS}
    clutter, _ = sl._assemble_clutter(parts, barrier, CONFIG)
    feasible, reached = check(layout.replace(objects=barrier, clutter=clutter))
    assert not bool(feasible) and not np.any(np.asarray(reached))


def test_repair_keeps_layouts_feasible_or_flags_them(hard):
    layouts, params = hard
    fixable = slice(0, 5)
    assert layouts.feasible[fixable].all()
    # The raw draws were blocked often: repair needed redraws and clutter removal ...
    assert np.any(layouts.attempts[fixable] > 1) and np.any(layouts.thinning_rounds[fixable] > 0)
    # ... and removal is targeted: most objects survive.
    assert np.all(layouts.objects.mask[fixable].sum(-1) >= 20)
    # A robot that cannot fit anywhere: every try and every round spent, all clutter dropped, flagged.
    assert not layouts.feasible[5]
    assert layouts.attempts[5] == CONFIG.max_tries and layouts.thinning_rounds[5] == CONFIG.thinning_rounds
    assert layouts.objects.mask[5].sum() == 0


def test_occupancy_and_orca_edges(varied):
    layouts, _ = varied
    layout = jax.tree.map(jnp.asarray, jax.tree.map(lambda x: x[0], layouts))
    grid = occupancy(layout)
    assert grid.occupied.shape == CONFIG.grid_shape
    # A known occupied world point: the bench centre; a known free one: the bench access point.
    for point, occupied in ((layout.bench_center, True), (layout.bench_access, False)):
        row, col, inside = maps.point_cell(point, grid.origin, grid.resolution, grid.shape)
        assert bool(inside) and bool(grid.occupied[row, col]) == occupied
    low_free = occupied_without_low(layout)
    assert int(low_free.sum()) < int(grid.occupied.sum())

    edges = obstacle_edges(layout)
    c = host(layout.clutter)
    polygons = [np.stack([a, b]) for a, b in zip(c.segment_start, c.segment_end)]
    polygons += list(np.asarray(geo.box_polygons(layout.clutter)))
    theta = 2 * np.pi * np.arange(8) / 8
    ring = np.stack([np.cos(theta), np.sin(theta)], -1) / np.cos(np.pi / 8)
    polygons += [centre + r * ring for centre, r in zip(c.circle_center, c.circle_radius)]
    reference = orca.make_obstacle_edges(polygons)
    mask = np.concatenate([np.repeat(c.segment_mask, 2), np.repeat(c.box_mask, 4), np.repeat(c.circle_mask, 8)])
    assert np.array_equal(np.asarray(edges.mask), mask)
    for name in ("point", "next_point", "unit_dir", "prev_dir", "next_dir", "convex", "next_convex"):
        np.testing.assert_allclose(
            np.asarray(getattr(edges, name))[mask], np.asarray(getattr(reference, name))[mask], atol=1e-4, err_msg=name
        )


def test_placement_clutter_is_a_conservative_edge_test(varied):
    """Workers are placed by the primitives' signed distance (circles grown to their polygon's circumscribed
    radius): a point it calls clear is clear of every ORCA edge too, and the two tests rarely disagree."""
    from envs import site_workers as sw

    layouts, _ = varied
    layout = jax.tree.map(jnp.asarray, jax.tree.map(lambda x: x[4], layouts))  # the densest clutter
    clutter, edges = sl.placement_clutter(layout), obstacle_edges(layout)
    points = jax.random.uniform(jax.random.PRNGKey(3), (4000, 2)) * layout.area_size
    by_primitive = np.asarray(jax.vmap(lambda p: sw.clear_of(p, 0.4, clutter))(points))
    by_edge = np.asarray(jax.vmap(lambda p: sw.clear_of(p, 0.4, edges))(points))
    assert not np.any(by_primitive & ~by_edge)
    assert 0.2 < by_primitive.mean() < 0.98 and (by_edge & ~by_primitive).mean() < 0.02


def test_placement_tests_the_later_candidates_only_where_needed_with_the_same_result(varied, monkeypatch):
    """init_workers tests 4 candidates per worker everywhere and the other 12 only where none of those is clear
    (sparse.where_needed): the workers equal testing all 16 at once, on the densest layout, batched."""
    from envs import site_workers as sw

    layouts, _ = varied
    layout = jax.tree.map(jnp.asarray, jax.tree.map(lambda x: x[4], layouts))
    params = sw.make_worker_params(4, num_workers=4, zone_spread=2.5)

    def draw(keys):
        return jax.jit(
            jax.vmap(
                lambda k: sw.init_workers(
                    k, layout.zone_centers, layout.zone_mask, None, params, 4, sl.placement_clutter(layout)
                )
            )
        )(keys)

    keys = jax.random.split(jax.random.PRNGKey(11), 256)
    needed = []
    where_needed = sw.sparse.where_needed

    def spy(fn, need, *args, **kwargs):
        jax.debug.callback(lambda n: needed.append(np.asarray(n)), need)
        return where_needed(fn, need, *args, **kwargs)

    monkeypatch.setattr(sw.sparse, "where_needed", spy)
    staged = draw(keys)
    assert 0 < np.concatenate([n.ravel() for n in needed]).sum()  # the later candidates were needed somewhere
    monkeypatch.setattr(sw, "_FIRST_CANDIDATES", sw._NUM_CANDIDATES)
    at_once = draw(keys)
    for a, b in zip(jax.tree.leaves(staged), jax.tree.leaves(at_once)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_params_validation_and_overrides():
    p = sl.params_from_overrides(["num_tall=3", "area_size=[30,20]", "passage_width=1.1"])
    assert int(p.num_tall) == 3 and np.allclose(p.area_size, [30, 20])
    with pytest.raises(ValueError, match="unknown site layout parameters"):
        sl.make_params(num_trees=3)
    with pytest.raises(ValueError, match="num_zones"):
        sl.make_params(num_zones=0)
    with pytest.raises(ValueError, match="bench_distance_min"):
        sl.make_params(bench_distance_min=21)
    with pytest.raises(ValueError, match="shape"):
        sl.make_params(tall_mix=[1, 1])
    with pytest.raises(ValueError, match="integer"):
        sl.make_params(num_low=2.5)


def test_layouts_from_keys_match_generate_layouts(varied):
    layouts, params = varied
    keys = jax.random.split(jax.random.PRNGKey(7), BATCH)  # what generate_layouts(PRNGKey(7), BATCH, ...) uses
    again = host(sl.generate_layouts_from_keys(keys, sl.stack_params(params), CONFIG))
    for a, b in zip(jax.tree.leaves(layouts), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)


def test_navigation_fields_lead_from_the_bench_to_every_reachable_zone(varied):
    layouts, _ = varied
    res, shape = CONFIG.nav_resolution, CONFIG.nav_shape
    for i in range(BATCH):
        fields = layouts.nav_fields[i]
        assert fields.shape == (1 + CONFIG.max_zones, *shape)
        bench = layouts.bench_access[i]
        assert fields[0][int(bench[1] / res), int(bench[0] / res)] == 0.0
        for z in np.flatnonzero(layouts.zone_reachable[i]):
            access = layouts.zone_access[i, z]
            row, col = int(access[1] / res), int(access[0] / res)
            assert fields[1 + z][row, col] == 0.0
            # the bench is reachable along the zone's field, at no less than the straight-line distance
            near = fields[1 + z][
                max(int(bench[1] / res) - 2, 0) : int(bench[1] / res) + 3,
                max(int(bench[0] / res) - 2, 0) : int(bench[0] / res) + 3,
            ]
            assert np.isfinite(near).any()
            assert near[np.isfinite(near)].min() >= np.linalg.norm(access - bench) - 3 * res

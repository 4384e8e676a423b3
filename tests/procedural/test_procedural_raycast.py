"""The analytic ray caster: hits lie on the surfaces, normals face the ray, misses really miss."""

from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from synth.raycast import Primitives, cast


def _rot_y(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float32)


def prims(boxes=(), cylinders=(), spheres=()) -> Primitives:
    """``boxes``: (center, half, yaw, inside); ``cylinders``: (center, radius, half, yaw); ``spheres``: (center, r)."""
    f = lambda rows, shape: torch.tensor(rows, dtype=torch.float32).reshape(-1, *shape)
    return Primitives(
        box_center=f([b[0] for b in boxes], (3,)), box_rot=torch.stack([_rot_y(b[2]) for b in boxes]).reshape(-1, 3, 3)
        if boxes else torch.zeros(0, 3, 3), box_half=f([b[1] for b in boxes], (3,)),
        box_inside=torch.tensor([b[3] for b in boxes], dtype=torch.bool),
        box_mat=torch.arange(6 * len(boxes)).reshape(-1, 6),
        cyl_center=f([c[0] for c in cylinders], (3,)),
        cyl_rot=torch.stack([_rot_y(c[3]) for c in cylinders]) if cylinders else torch.zeros(0, 3, 3),
        cyl_radius=f([c[1] for c in cylinders], ()), cyl_half=f([c[2] for c in cylinders], ()),
        cyl_mat=torch.arange(3 * len(cylinders)).reshape(-1, 3),
        sph_center=f([s[0] for s in spheres], (3,)),
        sph_rot=torch.eye(3).expand(len(spheres), 3, 3).clone(), sph_radius=f([s[1] for s in spheres], ()),
        sph_mat=torch.arange(len(spheres)))


def random_rays(seed: int, n: int = 512, origin=(0.0, 0.0, 0.0)) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    dirs = torch.randn(n, 3, generator=g)
    dirs[:, 2] = dirs[:, 2].abs() + 0.5  # camera-like: forward, with z = 1 after scaling
    dirs = dirs / dirs[:, 2:3]
    return torch.tensor(origin, dtype=torch.float32), dirs


coord = st.floats(-2.0, 2.0)
size = st.floats(0.1, 1.5)


@settings(max_examples=40, deadline=None)
@given(cx=coord, cy=coord, cz=st.floats(3.0, 8.0), r=size, seed=st.integers(0, 1000))
def test_sphere_hits_are_on_the_surface_and_misses_miss(cx, cy, cz, r, seed):
    origin, dirs = random_rays(seed)
    centre = torch.tensor([cx, cy, cz])
    hits = cast(origin, dirs, prims(spheres=[((cx, cy, cz), r)]))
    p = origin + hits.t[:, None] * dirs
    on = hits.mask
    assert torch.allclose((p[on] - centre).norm(dim=-1), torch.full((int(on.sum()),), r), atol=1e-3 * (1 + cz))
    # A ray misses exactly when the centre is farther than r from its line.
    unit = dirs / dirs.norm(dim=-1, keepdim=True)
    line_distance = torch.linalg.cross(unit, centre.expand_as(unit)).norm(dim=-1)
    clear = (line_distance - r).abs() > 1e-3
    assert torch.equal(on[clear], (line_distance < r)[clear])
    assert torch.all((hits.normal[on] * dirs[on]).sum(-1) <= 1e-6)  # normals face the viewer
    torch.testing.assert_close(hits.normal[on].norm(dim=-1), torch.ones(int(on.sum())))


@settings(max_examples=40, deadline=None)
@given(cx=coord, cy=coord, cz=st.floats(4.0, 8.0), hx=size, hy=size, hz=size, yaw=st.floats(0, 6.3),
       seed=st.integers(0, 1000))
def test_box_hits_are_on_the_faces(cx, cy, cz, hx, hy, hz, yaw, seed):
    origin, dirs = random_rays(seed)
    hits = cast(origin, dirs, prims(boxes=[((cx, cy, cz), (hx, hy, hz), yaw, False)]))
    on = hits.mask
    p = origin + hits.t[on, None] * dirs[on]
    local = (p - torch.tensor([cx, cy, cz])) @ _rot_y(yaw)
    ratio = (local.abs() / torch.tensor([hx, hy, hz])).amax(-1)
    torch.testing.assert_close(ratio, torch.ones_like(ratio), atol=2e-3, rtol=0)
    # Normals are the face axes, facing the camera, and the material says which face.
    n_local = hits.normal[on] @ _rot_y(yaw)
    assert torch.allclose(n_local.abs().amax(-1), torch.ones(int(on.sum())), atol=1e-5)
    assert torch.all((hits.normal[on] * dirs[on]).sum(-1) < 0)
    assert torch.all((hits.material[on] >= 0) & (hits.material[on] < 6))


@settings(max_examples=30, deadline=None)
@given(w=st.floats(2.0, 6.0), h=st.floats(2.0, 4.0), d=st.floats(2.0, 8.0), seed=st.integers(0, 1000))
def test_every_ray_from_inside_a_room_hits_a_wall(w, h, d, seed):
    origin, dirs = random_rays(seed)
    room = prims(boxes=[((0.0, 0.0, d / 2 - 0.5), (w / 2, h / 2, d / 2), 0.0, True)])
    hits = cast(origin, dirs, room)
    assert hits.mask.all() and torch.all(hits.t > 0)
    p = origin + hits.t[:, None] * dirs
    local = (p - torch.tensor([0.0, 0.0, d / 2 - 0.5])).abs() / torch.tensor([w / 2, h / 2, d / 2])
    torch.testing.assert_close(local.amax(-1), torch.ones(len(p)), atol=2e-3, rtol=0)
    assert torch.all((hits.normal * dirs).sum(-1) < 0)  # walls face inwards, towards the camera


@settings(max_examples=40, deadline=None)
@given(cx=coord, cz=st.floats(4.0, 8.0), r=size, half=size, seed=st.integers(0, 1000))
def test_cylinder_hits_are_on_the_side_or_caps(cx, cz, r, half, seed):
    origin, dirs = random_rays(seed, origin=(0.0, 1.5, 0.0))  # from above: caps get hit too
    hits = cast(origin, dirs, prims(cylinders=[((cx, 0.0, cz), r, half, 0.3)]))
    on = hits.mask
    p = origin + hits.t[on, None] * dirs[on] - torch.tensor([cx, 0.0, cz])
    radial = p[:, [0, 2]].norm(dim=-1)
    on_side = ((radial - r).abs() < 2e-3 * (1 + cz)) & (p[:, 1].abs() <= half + 1e-3)
    on_cap = ((p[:, 1].abs() - half).abs() < 2e-3 * (1 + cz)) & (radial <= r + 1e-3)
    assert torch.all(on_side | on_cap)
    assert torch.all((hits.normal[on] * dirs[on]).sum(-1) <= 1e-6)


def test_closest_primitive_wins_and_depth_is_z():
    origin = torch.zeros(3)
    dirs = torch.tensor([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0]])
    scene = prims(boxes=[((0.0, 0.0, 5.0), (2.0, 2.0, 0.1), 0.0, False)], spheres=[((0.0, 0.0, 3.0), 0.5)])
    hits = cast(origin, dirs, scene)
    torch.testing.assert_close(hits.t[0], torch.tensor(2.5))  # the sphere in front of the slab
    torch.testing.assert_close(hits.t[1], torch.tensor(4.9))  # z-depth of the slab's face, not ray length
    assert hits.material[1] == 4  # the slab's -z face

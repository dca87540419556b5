"""The jitted dynamics at the disk wall, where XLA's recomputed comparisons once disagreed.

An agent exactly on the wall (|p| = size) sits where ``sq > size**2`` is decided by one rounding.
XLA:CPU recomputes such a comparison in several fusions, and the copies can disagree; the
boundary's old guarded rsqrt then "projected" an agent at |p| = 50 to 1,858 (recorded below from a
Collection training rollout; eager execution gave 50), and the speed clip could return 10x the
velocity. Both tests fail on that code and pass on the unguarded form in ``geometry``.
"""
import jax
import jax.numpy as jnp
import numpy as np

from hepn_jax.envs import geometry as geo
from hepn_jax.envs.base import WorldConfig
from test_rendezvous import np_step

C = WorldConfig()
KW = dict(arena="disk", size=C.arena_size, dt=C.dt, substeps=C.substeps, damping=C.damping,
          accel=C.accel, max_speed=C.max_speed)
integrate = jax.jit(lambda p, v, a: geo.integrate(p, v, a, **KW))

# One env of the rollout (update 21, seed 1, step 112 of env 8): agent 4 is on the wall.
POS = [[42.03914260864258, -6.81036376953125], [-20.717405319213867, 39.0280647277832],
       [16.608673095703125, 15.632364273071289], [40.43485641479492, -8.89972972869873],
       [-33.337894439697266, -37.25138854980469], [-32.2014274597168, -3.332583427429199],
       [-17.47277069091797, 13.235477447509766], [-2.2604849338531494, 28.82378578186035],
       [43.777748107910156, 20.724288940429688], [4.660604000091553, -36.69403839111328]]
VEL = [[-1.8713152408599854, -1.4419151544570923], [0.276383638381958, -0.2468716949224472],
       [0.44292789697647095, 1.5909535884857178], [0.7757274508476257, -2.0080103874206543],
       [-0.792130172252655, 0.42911720275878906], [-0.5917600393295288, 0.09835905581712723],
       [-3.6870036125183105, 0.8225749135017395], [0.43561410903930664, -1.0186612606048584],
       [-1.5126999616622925, 0.7302541732788086], [1.446460247039795, -2.7960381507873535]]
ACT = [[-0.10248735547065735, -0.14077919721603394], [-0.37121784687042236, -0.29324689507484436],
       [-1.0333689451217651, -0.18995767831802368], [0.11002082377672195, -0.11177477240562439],
       [-1.1285146474838257, 1.0212090015411377], [0.11724946647882462, 0.25050365924835205],
       [-0.2627832889556885, -1.3360023498535156], [0.031260568648576736, 0.1725980043411255],
       [0.5527858138084412, -0.41961967945098877], [0.2344607561826706, 1.0646939277648926]]


def test_recorded_wall_case_matches_numpy():
    pos, vel, act = (np.asarray(a, np.float32) for a in (POS, VEL, ACT))
    p, v = integrate(pos, vel, act)
    want_p, want_v = np_step(pos, vel, act, C)
    np.testing.assert_allclose(np.asarray(p), want_p, atol=1e-3)
    np.testing.assert_allclose(np.asarray(v), want_v, atol=1e-3)


def test_agents_on_the_wall_stay_in_the_arena_and_under_the_speed_limit():
    k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(0), 4)
    shape = (4096, 10)
    angle = jax.random.uniform(k1, shape, maxval=2 * np.pi)
    radius = C.arena_size - 0.05 * jax.random.uniform(k2, shape)
    pos = jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle)], -1)
    vel = geo.clip_speed(3.0 * jax.random.normal(k3, shape + (2,)), C.max_speed)
    act = 2.0 * jax.random.normal(k4, shape + (2,))
    p, v = jax.jit(jax.vmap(lambda p, v, a: geo.integrate(p, v, a, **KW)))(pos, vel, act)
    assert float(jnp.max(jnp.linalg.norm(p, axis=-1))) <= C.arena_size + 1e-3
    assert float(jnp.max(jnp.linalg.norm(v, axis=-1))) <= C.max_speed + 1e-3



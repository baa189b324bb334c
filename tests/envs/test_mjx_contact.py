"""envs.mjx_contact: plane-capsule contact frames as MuJoCo's C engine makes them."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import cibc_jax.envs  # noqa: F401  (installs the frames)
from cibc_jax.envs.mjx_contact import plane_capsule_frame

TILTED_CAPSULE = """
<mujoco>
  <option cone="pyramidal"/>
  <worldbody>
    <geom type="plane" size="5 5 .1"/>
    <body pos="0 0 {height}" euler="{tilt} 0 {yaw}">
      <freejoint/>
      <geom type="capsule" size=".05 .2" condim="3"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize("tilt", [20.0, 50.0])
def test_the_frame_is_mujocos_for_near_vertical_and_tilted_capsules(tilt):
    """At 20 degrees from the normal MJX 3.17 used a fixed tangent (its projection test is < 0.5);
    MuJoCo uses the projected axis there too. At 50 degrees both agree already."""
    height = 0.2 * np.cos(np.radians(tilt)) + 0.05 - 0.005  # the lower end 5 mm into the floor
    m = mujoco.MjModel.from_xml_string(TILTED_CAPSULE.format(tilt=tilt, yaw=35.0, height=height))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert d.ncon >= 1
    c_frames = np.asarray([d.contact[i].frame.reshape(3, 3) for i in range(d.ncon)])
    dx = jax.jit(mjx.forward)(mjx.put_model(m), mjx.put_data(m, d))
    contact = dx._impl.contact
    touching = np.asarray(contact.dist) < 0
    ours = np.asarray(contact.frame)[touching]
    assert len(ours) == d.ncon
    for frame in ours:
        np.testing.assert_allclose(frame, c_frames[0], atol=1e-5)


def test_frame_by_hand():
    normal = jnp.array([0.0, 0.0, 1.0])
    axis = jnp.array([np.sin(0.3) * np.cos(0.6), np.sin(0.3) * np.sin(0.6), np.cos(0.3)])
    frame = np.asarray(plane_capsule_frame(normal, axis))
    np.testing.assert_allclose(frame[1], [np.cos(0.6), np.sin(0.6), 0.0], atol=1e-6)  # the axis's projection
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-6)                 # orthonormal
    np.testing.assert_allclose(np.cross(frame[0], frame[1]), frame[2], atol=1e-6)     # right-handed
    upright = np.asarray(plane_capsule_frame(normal, normal))                         # undefined: y
    np.testing.assert_allclose(upright[1], [0.0, 1.0, 0.0], atol=1e-6)

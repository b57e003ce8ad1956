<!-- HyQ on a flat floor.  Terrain geoms: contype=0, conaffinity=1 (they collide with the
     robot's feet and trunk only; see hyq.xml). -->
<mujoco model="hyq_flat">
  <include file="hyq.xml"/>
  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" contype="0" conaffinity="1" condim="3"
          friction="1.0 0.005 0.0001" rgba="0.8 0.8 0.8 1"/>
  </worldbody>
</mujoco>

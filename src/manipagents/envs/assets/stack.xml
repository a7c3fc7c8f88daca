<!-- Stack: put the small red cube (A, 4 cm) on the green cube (B, 5 cm). -->
<mujoco model="stack">
  <include file="scene.xml"/>
  <include file="gripper.xml"/>
  <worldbody>
    <body name="cubeA" pos="0.05 0 0.82">
      <freejoint name="cubeA_free"/>
      <geom name="cubeA" type="box" size="0.02 0.02 0.02" density="500" rgba="0.8 0.15 0.15 1"
            contype="1" conaffinity="3"/>
    </body>
    <body name="cubeB" pos="-0.05 0 0.825">
      <freejoint name="cubeB_free"/>
      <geom name="cubeB" type="box" size="0.025 0.025 0.025" density="500" rgba="0.15 0.6 0.2 1"
            contype="1" conaffinity="3"/>
    </body>
  </worldbody>
</mujoco>

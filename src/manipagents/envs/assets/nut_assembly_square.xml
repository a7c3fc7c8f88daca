<!-- NutAssemblySquare: fit the square nut (a ring with a handle) over the square peg.
     The nut body frame is at the ring centre; the handle extends along the nut's +x. -->
<mujoco model="nut_assembly_square">
  <include file="scene.xml"/>
  <include file="gripper.xml"/>
  <asset>
    <material name="nut" rgba="0.8 0.65 0.2 1"/>
    <material name="peg" rgba="0.35 0.35 0.4 1"/>
  </asset>
  <worldbody>
    <body name="peg" pos="0.23 0.1 0.8">
      <geom name="peg" type="box" pos="0 0 0.05" size="0.0125 0.0125 0.05" material="peg"/>
    </body>
    <body name="nut" pos="-0.11 0.17 0.81">
      <freejoint name="nut_free"/>
      <geom name="nut_wall_px" type="box" pos="0.031 0 0" size="0.006 0.037 0.01" density="500"
            material="nut" contype="1" conaffinity="3"/>
      <geom name="nut_wall_nx" type="box" pos="-0.031 0 0" size="0.006 0.037 0.01" density="500"
            material="nut" contype="1" conaffinity="3"/>
      <geom name="nut_wall_py" type="box" pos="0 0.031 0" size="0.025 0.006 0.01" density="500"
            material="nut" contype="1" conaffinity="3"/>
      <geom name="nut_wall_ny" type="box" pos="0 -0.031 0" size="0.025 0.006 0.01" density="500"
            material="nut" contype="1" conaffinity="3"/>
      <geom name="nut_handle" type="box" pos="0.067 0 0" size="0.03 0.009 0.01" density="500"
            material="nut" contype="1" conaffinity="3"/>
      <site name="nut_handle" pos="0.07 0 0" size="0.004" group="4"/>
    </body>
  </worldbody>
</mujoco>

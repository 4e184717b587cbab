<!-- Pointmass in a four-room maze: a 0.6 x 0.6 arena split by a plus of walls (see TASKS.md). -->
<mujoco model="pointmass_maze">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>

  <option timestep="0.02">
    <!-- Without warm start the solver is a pure function of (qpos, qvel, ctrl): restores are exact. -->
    <flag warmstart="disable"/>
  </option>

  <default>
    <joint type="slide" limited="true" range="-.29 .29" damping="1"/>
    <motor gear=".1" ctrlrange="-1 1" ctrllimited="true"/>
    <default class="wall">
      <geom type="box" material="decoration"/>
    </default>
  </default>

  <worldbody>
    <light name="light" pos="0 0 1"/>
    <camera name="fixed" pos="0 0 .75" quat="1 0 0 0"/>
    <!-- The floor only carries the agent visually: touching it would add friction. -->
    <geom name="ground" type="plane" pos="0 0 0" size=".3 .3 .1" material="grid" contype="0" conaffinity="0"/>
    <geom name="wall_x" type="plane" pos="-.3 0 .02" zaxis="1 0 0" size=".02 .3 .02" material="decoration"/>
    <geom name="wall_y" type="plane" pos="0 -.3 .02" zaxis="0 1 0" size=".3 .02 .02" material="decoration"/>
    <geom name="wall_neg_x" type="plane" pos=".3 0 .02" zaxis="-1 0 0" size=".02 .3 .02" material="decoration"/>
    <geom name="wall_neg_y" type="plane" pos="0 .3 .02" zaxis="0 -1 0" size=".3 .02 .02" material="decoration"/>
    <geom name="maze_horizontal" class="wall" pos="0 0 .02" size=".18 .02 .02"/>
    <geom name="maze_vertical" class="wall" pos="0 0 .02" size=".02 .18 .02"/>

    <body name="pointmass" pos="0 0 .01">
      <joint name="root_x" axis="1 0 0"/>
      <joint name="root_y" axis="0 1 0"/>
      <geom name="pointmass" type="sphere" size=".01" material="self" mass=".3"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="t1" joint="root_x"/>
    <motor name="t2" joint="root_y"/>
  </actuator>
</mujoco>

<?xml version="1.0"?>
<!-- A light 2-DOF arm on two direct-drive T-Motor AK80-9 (9 N m rated): aluminium links of
     0.25 m (1.0 kg with the elbow motor) and 0.2 m (0.5 kg with a small payload), both
     turning about y (gravity along -z; q = 0 hanging down). Its inertia is a few hundredths
     of the paper's arm's, so the same torque moves it fast: what hil tune, hil check and
     hil certify must take into account on the rig (max_speed_deg_s, the MIT profile's
     period of delay). -->
<robot name="light2dof">
  <link name="base"/>
  <link name="link1">
    <inertial>
      <origin xyz="0 0 -0.125"/>
      <mass value="1.0"/>
      <inertia ixx="0.0052" ixy="0" ixz="0" iyy="0.0052" iyz="0" izz="0.0052"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial>
      <origin xyz="0 0 -0.1"/>
      <mass value="0.5"/>
      <inertia ixx="0.0017" ixy="0" ixz="0" iyy="0.0017" iyz="0" izz="0.0017"/>
    </inertial>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="9" velocity="20"/>
    <dynamics damping="0.05" friction="0.1"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 -0.25"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="9" velocity="20"/>
    <dynamics damping="0.02" friction="0.05"/>
  </joint>
</robot>

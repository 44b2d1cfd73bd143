<?xml version='1.0' encoding='UTF-8'?>
<!-- truck_drivetrain: vehicle acceleration, engine torque, wheel speed and the ISO 2631-1 comfort
     metrics, the same curves as config/foxglove_layout.json. Open a recording with
     File > Load data (the MCAP data loader), or stream live with the ROS2 Topic Subscriber,
     then File > Load layout. Curve names follow PlotJuggler's ROS parser: TOPIC/field/path,
     JointState as TOPIC/JOINT/velocity, DiagnosticArray as TOPIC/STATUS NAME/KEY. -->
<root>
 <tabbed_widget name="Main Window" parent="main_window">
  <Tab tab_name="truck_drivetrain" containers="1">
   <Container>
    <DockSplitter orientation="-" count="2" sizes="0.5;0.5">
     <DockSplitter orientation="|" count="2" sizes="0.5;0.5">
      <DockArea name="vehicle acceleration [m/s²]">
       <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
        <range left="0" right="14" bottom="-1" top="1"/>
        <limitY/>
        <curve name="/vehicle/acceleration/accel/linear/x" color="#1f77b4"/>
       </plot>
      </DockArea>
      <DockArea name="engine torque [N·m]">
       <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
        <range left="0" right="14" bottom="0" top="900"/>
        <limitY/>
        <curve name="/engine/torque_applied/data" color="#d62728"/>
        <curve name="/engine/torque/data" color="#ff7f0e"/>
       </plot>
      </DockArea>
     </DockSplitter>
     <DockSplitter orientation="|" count="2" sizes="0.5;0.5">
      <DockArea name="wheel speed [rad/s]">
       <plot mode="TimeSeries" style="Lines" flip_x="false" flip_y="false">
        <range left="0" right="14" bottom="0" top="1"/>
        <limitY/>
        <curve name="/drivetrain/joint_states/wheel/velocity" color="#2ca02c"/>
       </plot>
      </DockArea>
      <DockArea name="comfort, ISO 2631-1 Wd [m/s², VDV m/s^1.75]">
       <plot mode="TimeSeries" style="LinesAndDots" flip_x="false" flip_y="false">
        <range left="0" right="14" bottom="0" top="1"/>
        <limitY/>
        <curve name="/comfort/comfort: ISO 2631-1 Wd (x, seated)/a_w" color="#9467bd"/>
        <curve name="/comfort/comfort: ISO 2631-1 Wd (x, seated)/running_rms" color="#8c564b"/>
        <curve name="/comfort/comfort: ISO 2631-1 Wd (x, seated)/mtvv" color="#e377c2"/>
        <curve name="/comfort/comfort: ISO 2631-1 Wd (x, seated)/vdv" color="#7f7f7f"/>
       </plot>
      </DockArea>
     </DockSplitter>
    </DockSplitter>
   </Container>
  </Tab>
  <currentTabIndex index="0"/>
 </tabbed_widget>
 <use_relative_time_offset enabled="1"/>
 <Plugins>
  <plugin ID="ROS2 Topic Subscriber">
   <use_header_stamp value="false"/>
   <selected_topics value="/vehicle/acceleration;/engine/torque_applied;/engine/torque;/drivetrain/joint_states;/comfort"/>
  </plugin>
 </Plugins>
 <customMathEquations/>
 <snippets/>
</root>

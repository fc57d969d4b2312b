<?xml version="1.0"?>
<!--
  The experiment graph: stage_node, camera_node, estimator_node, ilc_node and, with record:=true,
  trial_recorder, all loading one experiment file.

    ros2 launch mems_ilc_ros experiment.launch.xml experiment:=paper_d_sine4hz_kf_beta
    ros2 launch mems_ilc_ros experiment.launch.xml namespace:=lab1 start:=true record:=false

  mems-ilc starts its one-process-per-node graph from this same file (mems_ilc_ros/launch_file.py
  reads it), passing params_file:= with the run's effective parameters. The run's key
  (auth_key_file, made by `mems-ilc key PATH`) comes from the parameter file's /** block: without it
  stage_node refuses to start.
-->
<launch>
  <arg name="experiment" default="paper_d_sine4hz_kf_beta"
       description="experiment file in share/mems_ilc_ros/config/experiments, without .yaml"/>
  <arg name="params_file"
       default="$(find-pkg-share mems_ilc_ros)/config/experiments/$(var experiment).yaml"
       description="parameter file every node loads (default: the experiment's)"/>
  <arg name="namespace" default=""
       description="namespace of every node, topic and service, e.g. lab1 (empty: none)"/>
  <arg name="record" default="true" description="start trial_recorder: a rosbag2 bag of the run">
    <choice value="true"/>
    <choice value="false"/>
  </arg>
  <arg name="start" default="false"
       description="ilc_node starts the experiment by itself once the graph is connected (else call ilc/start)">
    <choice value="true"/>
    <choice value="false"/>
  </arg>

  <group>
    <push-ros-namespace namespace="$(var namespace)"/>

    <!-- stage_node publishes /clock, so it alone runs on wall time -->
    <node pkg="mems_ilc_ros" exec="stage_node" name="stage_node">
      <param from="$(var params_file)"/>
      <param name="use_sim_time" value="false"/>
    </node>
    <node pkg="mems_ilc_ros" exec="camera_node" name="camera_node">
      <param from="$(var params_file)"/>
      <param name="use_sim_time" value="true"/>
    </node>
    <node pkg="mems_ilc_ros" exec="estimator_node" name="estimator_node">
      <param from="$(var params_file)"/>
      <param name="use_sim_time" value="true"/>
    </node>
    <node pkg="mems_ilc_ros" exec="ilc_node" name="ilc_node">
      <param from="$(var params_file)"/>
      <param name="use_sim_time" value="true"/>
      <param name="autostart" value="$(var start)"/>
    </node>
    <node pkg="mems_ilc_ros" exec="trial_recorder" name="trial_recorder" if="$(var record)">
      <param from="$(var params_file)"/>
      <param name="use_sim_time" value="true"/>
    </node>
  </group>
</launch>

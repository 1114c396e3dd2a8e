<?xml version="1.0"?>
<!--
  Package manifest so that Drake's PackageMap resolves package://pbts_drake/... to this
  folder (pbts_drake/sdf/). It lives inside the Python package so that a non-editable
  pip install ships the models with the code.
-->
<package format="2">
  <name>pbts_drake</name>
  <version>0.1.0</version>
  <description>
    Models for pbts-drake: ABB IRB 120-3/0.58 arm, TacTip optical tactile sensor and the
    test objects (sphere, disk) of the pose-based tactile servoing experiments.
  </description>
  <maintainer email="pbts-drake@example.com">pbts-drake developers</maintainer>
  <license>BSD-3-Clause</license>
</package>

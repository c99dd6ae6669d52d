<?xml version="1.0"?>
<package format="2">
  <name>lapclip</name>
  <version>0.1.0</version>
  <description>lapclip's robot, tool, bench and phantom models (package://lapclip/...)</description>
  <maintainer email="lapclip@example.org">lapclip</maintainer>
  <license>BSD-3-Clause</license>
</package>

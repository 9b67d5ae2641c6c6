<?xml version="1.0" encoding="UTF-8"?>
<!-- SumoRampMerge-v0 network, built by netconvert at first use (envs/sumo/network.py).
     x along the main road (direction of travel), y to the left, metres; lanes
     spread to the right of the nodes' line y = 0 (3.5 m lanes). See docs/sumo.md. -->
<nodes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/nodes_file.xsd">
    <node id="main_start" x="-300.0" y="0.0" type="priority"/>
    <node id="ramp_start" x="-120.27" y="-23.85" type="priority"/>
    <node id="acc_start" x="0.0" y="0.0" type="priority"/>
    <node id="acc_end" x="120.0" y="0.0" type="priority"/>
    <node id="main_end" x="250.0" y="0.0" type="priority"/>
</nodes>

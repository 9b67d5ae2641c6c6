<?xml version="1.0" encoding="UTF-8"?>
<!-- The acceleration lane (merge_0) has no successor: the ego changes to the
     right main lane (merge_1) before its end. -->
<connections xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/connections_file.xsd">
    <connection from="main_in" to="merge" fromLane="0" toLane="1"/>
    <connection from="main_in" to="merge" fromLane="1" toLane="2"/>
    <connection from="ramp" to="merge" fromLane="0" toLane="0"/>
    <connection from="merge" to="main_out" fromLane="1" toLane="0"/>
    <connection from="merge" to="main_out" fromLane="2" toLane="1"/>
</connections>

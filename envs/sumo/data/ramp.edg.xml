<?xml version="1.0" encoding="UTF-8"?>
<!-- main_in: 300 m, 2 lanes; merge: 120 m, 3 lanes (lane 0 = acceleration lane,
     ego only); main_out: 130 m, 2 lanes; ramp: 120 m, 1 lane (ego only): a 60 m
     straight at 12 deg, a 200 m radius arc back to 0 deg, a 20 m straight.
     Speed limit 16.67 m/s (60 km/h) everywhere. -->
<edges xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/edges_file.xsd">
    <edge id="main_in" from="main_start" to="acc_start" numLanes="2" speed="16.67" width="3.5" priority="3"/>
    <edge id="ramp" from="ramp_start" to="acc_start" numLanes="1" speed="16.67" width="3.5" priority="1" shape="-120.27,-23.85 -61.58,-11.37 -57.48,-10.54 -53.35,-9.80 -49.22,-9.15 -45.07,-8.58 -40.91,-8.10 -36.74,-7.70 -32.56,-7.39 -28.38,-7.18 -24.19,-7.04 -20.00,-7.00 0.00,-7.00">
        <lane index="0" allow="custom1"/>
    </edge>
    <edge id="merge" from="acc_start" to="acc_end" numLanes="3" speed="16.67" width="3.5" priority="3">
        <lane index="0" allow="custom1"/>
    </edge>
    <edge id="main_out" from="acc_end" to="main_end" numLanes="2" speed="16.67" width="3.5" priority="3"/>
</edges>

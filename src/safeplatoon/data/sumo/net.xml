<?xml version="1.0" encoding="UTF-8"?>
<!-- safeplatoon: one straight single-lane road, 10 km, written by hand (see README.md here). -->
<net version="1.20" junctionCornerDetail="5" limitTurnSpeed="5.50">
    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,10000.00,0.00" origBoundary="0.00,0.00,10000.00,0.00" projParameter="!"/>
    <edge id="road" from="start" to="end" priority="-1">
        <lane id="road_0" index="0" speed="100.00" length="10000.00" shape="0.00,-1.60 10000.00,-1.60"/>
    </edge>
    <junction id="end" type="dead_end" x="10000.00" y="0.00" incLanes="road_0" intLanes="" shape="10000.00,-3.20 10000.00,0.00"/>
    <junction id="start" type="dead_end" x="0.00" y="0.00" incLanes="" intLanes="" shape="0.00,0.00 0.00,-3.20"/>
</net>

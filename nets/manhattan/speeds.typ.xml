<?xml version="1.0" encoding="UTF-8"?>
<!-- Speeds (m/s) where an OSM way has no maxspeed tag, for New York City; netconvert loads this
     over SUMO's osmNetconvert.typ.xml, so only the speeds change. NYC's speed limit is 25 mph
     (11.18 m/s) unless posted (NYC Vehicle and Traffic Law, since 2014); the drives and
     parkways that OSM tags motorway or trunk are mostly posted at 40 mph (17.88 m/s), and their
     ramps at 25 mph. -->
<types>
    <type id="highway.motorway" speed="17.88"/>
    <type id="highway.trunk" speed="17.88"/>
    <type id="highway.motorway_link" speed="11.18"/>
    <type id="highway.trunk_link" speed="11.18"/>
    <type id="highway.primary" speed="11.18"/>
    <type id="highway.primary_link" speed="11.18"/>
    <type id="highway.secondary" speed="11.18"/>
    <type id="highway.secondary_link" speed="11.18"/>
    <type id="highway.tertiary" speed="11.18"/>
    <type id="highway.tertiary_link" speed="11.18"/>
    <type id="highway.unclassified" speed="11.18"/>
    <type id="highway.residential" speed="11.18"/>
    <type id="highway.living_street" speed="11.18"/>
</types>

<?xml version="1.0"?>
<!--
  fieldgw field dialect: what a survey UAV reports about a crop field besides moving machinery
  (which travels as common ADSB_VEHICLE / CAMERA_TRACKING_GEO_STATUS).

  Message ids 52500..52503: free in common.xml and ardupilotmega.xml (and in every dialect
  pymavlink 2.4.50 ships: csAirLink uses 52000-52001, cubepilot 50001-50005, storm32 60000+).
  Positions are WGS84 degE7; the gateway converts them to the field's ENU frame.
  Generate with pymavlink's mavgen (the gateway does it at first use and caches the result);
  MAVSDK reads the same file with load_custom_xml.
-->
<mavlink>
  <include>common.xml</include>
  <version>3</version>
  <dialect>52</dialect>
  <messages>
    <message id="52500" name="FIELD_TERRAIN_PATCH">
      <description>A patch of soft or muddy terrain: a disc (centre + radius) or a polygon of up to 8 vertices. Severity is T of the planner's mud weight beta*exp(T).</description>
      <field type="uint32_t" name="patch_id">Patch id, unique per UAV; a repeated id replaces the patch.</field>
      <field type="int32_t" name="lat" units="degE7">Latitude of the patch centre.</field>
      <field type="int32_t" name="lon" units="degE7">Longitude of the patch centre.</field>
      <field type="float" name="radius" units="m">Radius of the disc around the centre; 0 if only the polygon is given.</field>
      <field type="float" name="severity">Severity T (dimensionless, 0..50).</field>
      <field type="uint8_t" name="vertex_count">Number of polygon vertices used (0, or 3..8).</field>
      <field type="int32_t[8]" name="vertex_lat" units="degE7">Latitudes of the polygon vertices, in ring order.</field>
      <field type="int32_t[8]" name="vertex_lon" units="degE7">Longitudes of the polygon vertices, in ring order.</field>
    </message>
    <message id="52501" name="FIELD_ROW_BOX">
      <description>A detected plant-row bounding box: 4 corners in ring order.</description>
      <field type="uint32_t" name="row_id">Row box id.</field>
      <field type="int32_t[4]" name="corner_lat" units="degE7">Latitudes of the 4 corners.</field>
      <field type="int32_t[4]" name="corner_lon" units="degE7">Longitudes of the 4 corners.</field>
      <field type="float" name="confidence">Detection confidence, 0..1.</field>
    </message>
    <message id="52502" name="FIELD_HOTSPOT">
      <description>A hotspot: a disc where coverage matters (the planner's phi is non-zero there).</description>
      <field type="uint32_t" name="hotspot_id">Hotspot id.</field>
      <field type="int32_t" name="lat" units="degE7">Latitude of the centre.</field>
      <field type="int32_t" name="lon" units="degE7">Longitude of the centre.</field>
      <field type="float" name="radius" units="m">Radius of the disc.</field>
      <field type="float" name="weight">Weight (&gt; 0).</field>
    </message>
    <message id="52503" name="FIELD_SURVEY_STATUS">
      <description>Progress of a row survey (the FIELD_ROW_BOX detections of one pass). Sent at least once a second while surveying and a few times with done = 1 at the end of the pass; a gateway building its field from the rows starts the mission on done (docs/field-file.md).</description>
      <field type="uint32_t" name="survey_id">Survey pass id; a new pass (e.g. a second flight over missed rows) takes a new id.</field>
      <field type="uint32_t" name="rows_total">Rows the UAV expects to report in this pass; 0 if unknown.</field>
      <field type="uint32_t" name="rows_sent">FIELD_ROW_BOX messages sent so far in this pass.</field>
      <field type="uint8_t" name="done">1 when the pass is complete (no more rows of this survey_id), else 0.</field>
    </message>
  </messages>
</mavlink>

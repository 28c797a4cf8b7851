<?xml version="1.0"?>
<!--
  ESC_INFO (290) and ESC_STATUS (291): the two MAVLink messages flightsw uses that the installed
  pymavlink's shipped dialects lack (pymavlink 2.4.50: neither common nor ardupilotmega has them).

  Origin: the message and field definitions of MAVLink's common.xml (ids 290, 291), field for field
  as in the common.xml that MAVSDK 4.1.0 carries inside libcmavsdk.so (what the live link's
  mavlink_direct decodes with); descriptions shortened.  Wire order, CRC_EXTRA (ESC_INFO 251,
  ESC_STATUS 10) and the Python classes come from pymavlink's own mavgen
  (flightsw/telemetry/mavlink_codec.py), never from hand-packed structs.
  Only enums the project uses are kept.
-->
<mavlink>
  <version>3</version>
  <dialect>0</dialect>
  <enums>
    <enum name="ESC_CONNECTION_TYPE">
      <description>Protocol the ESCs are connected with.</description>
      <entry value="0" name="ESC_CONNECTION_TYPE_PPM"><description>Traditional PPM ESC.</description></entry>
      <entry value="1" name="ESC_CONNECTION_TYPE_SERIAL"><description>Serial bus connected ESC.</description></entry>
      <entry value="2" name="ESC_CONNECTION_TYPE_ONESHOT"><description>One shot PPM ESC.</description></entry>
      <entry value="3" name="ESC_CONNECTION_TYPE_I2C"><description>I2C ESC.</description></entry>
      <entry value="4" name="ESC_CONNECTION_TYPE_CAN"><description>CAN-bus ESC.</description></entry>
      <entry value="5" name="ESC_CONNECTION_TYPE_DSHOT"><description>DShot ESC.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="290" name="ESC_INFO">
      <description>ESC information, for up to 4 ESCs starting at index.</description>
      <field type="uint8_t" name="index" instance="true">Index of the first ESC in this message.</field>
      <field type="uint64_t" name="time_usec" units="us">Timestamp (Unix epoch or since boot).</field>
      <field type="uint16_t" name="counter">Counter of data packets received.</field>
      <field type="uint8_t" name="count">Total number of ESCs in all messages of this type.</field>
      <field type="uint8_t" name="connection_type" enum="ESC_CONNECTION_TYPE">Connection protocol of all ESCs.</field>
      <field type="uint8_t" name="info">Online/offline bit per ESC.</field>
      <field type="uint16_t[4]" name="failure_flags">Bitmap of ESC failure flags.</field>
      <field type="uint32_t[4]" name="error_count">Errors reported by each ESC since boot.</field>
      <field type="int16_t[4]" name="temperature" units="cdegC" invalid="[INT16_MAX]">Temperature of each ESC; INT16_MAX if not supplied.</field>
    </message>
    <message id="291" name="ESC_STATUS">
      <description>ESC telemetry, for up to 4 ESCs starting at index.</description>
      <field type="uint8_t" name="index" instance="true">Index of the first ESC in this message.</field>
      <field type="uint64_t" name="time_usec" units="us">Timestamp (Unix epoch or since boot).</field>
      <field type="int32_t[4]" name="rpm" units="rpm">Motor rpm of each ESC (negative for reverse rotation).</field>
      <field type="float[4]" name="voltage" units="V">Voltage measured by each ESC.</field>
      <field type="float[4]" name="current" units="A">Current measured by each ESC.</field>
    </message>
  </messages>
</mavlink>

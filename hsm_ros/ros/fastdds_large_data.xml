<?xml version="1.0" encoding="UTF-8" ?>
<!-- hsm_ros: Fast DDS participant profile for camera-sized messages.
     Fast DDS's default shared-memory segment (512 KB) cannot carry an image, so a larger one is
     sent over UDP in fragments, and a best-effort reader loses the whole sample when one
     fragment is lost: measured here, cross-process best-effort delivery of 600 KB+ messages
     failed for 2 of 3 messages. The PUBLISHER's segment is what matters, so camera drivers and
     bag players feeding hsm_node should use this profile too:
       export FASTRTPS_DEFAULT_PROFILES_FILE=<this file> -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>hsm_ros_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <maxMessageSize>67108864</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>hsm_ros_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="hsm_ros_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>hsm_ros_shm</transport_id>
        <transport_id>hsm_ros_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <!-- A new participant announces itself 20 times in its first 2 s (Fast DDS: 5 in 0.5 s).
           Measured on a loaded 2-core machine: with 5, a process started beside a running one on
           these transports matched it only at the next periodic announcement (every 3 s) in 4 of
           10 starts, which delayed hsm_replay's first message by 2-3 s; with 20, in none of 10. -->
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>20</count>
            <period><sec>0</sec><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>

<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for CHA-ROS on one host (see shared ENVIRONMENT.md, "DDS between processes"):
     a 16 MB shared-memory segment so 512x512 images and large meshes go through SHM in one piece,
     and UDPv4 restricted to the loopback interface. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>cha_shm</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>cha_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="cha_participant" is_default_profile="true">
      <rtps>
        <!-- A participant that misses a new peer's first announcements only meets it at its
             next periodic announcement (default every 3 s): with that default, 40 % of
             restarts measured 1.6-2.8 s to match; with 0.5 s, all matched within 0.6 s. -->
        <builtin>
          <discovery_config>
            <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
          </discovery_config>
        </builtin>
        <userTransports>
          <transport_id>cha_shm</transport_id>
          <transport_id>cha_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
    <!-- A reliable transient-local writer delivers its history to a late or restarted reader
         after a heartbeat/acknack round; at the 3 s default a restarted body_driver waited up
         to 2.3 s for the latched avatar, at 0.1 s 1.5 s at most (tests/test_body_driver_node.py). -->
    <data_writer profile_name="cha_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
      </times>
    </data_writer>
  </profiles>
</dds>

<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS profile of the overlay graph: raw 1080p frames cross processes through a
     64 MiB shared-memory segment, and UDP (discovery) stays on the loopback interface.
     Loaded through FASTRTPS_DEFAULT_PROFILES_FILE with
     ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT (LOCALHOST would replace these transports).
     Participants announce themselves every 100 ms (Fast DDS: 3 s) and are presumed dead
     5 s after their last announcement (20 s), so a killed one is forgotten soon. A
     restarted node learns of the running ones, and receives from them, only once it has
     their announcement: a registration killed mid-run was back with a registered overlay
     0.34-0.48 s after its restart (8 runs), against 0.32-0.91 s with 250 ms (11 runs) and
     up to 3 s with the defaults. Reliable writers send their periodic heartbeat every
     100 ms (Fast DDS: 3 s): a small sample (a compressed frame) carries none, so its
     readers acknowledge it only on the next one, and the ingest waits for the first
     frame's acknowledgements. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>overlay_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
      <maxMessageSize>67108864</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>overlay_udp_localhost</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="overlay_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>overlay_shm</transport_id>
        <transport_id>overlay_udp_localhost</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>5</sec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>100000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="overlay_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>100000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>

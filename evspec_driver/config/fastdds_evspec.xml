<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for evspec on one machine (env.sh points FASTRTPS_DEFAULT_PROFILES_FILE
  here). Why: a VGA scan stream is ~1000 packets/s of ~64 KB (45 MB/s). Fast DDS's default
  shared-memory segment (512 KB) holds only ~8 such packets, so a subscriber that is a few
  milliseconds late loses best-effort packets in the transport (measured: 28 % lost by
  bag_record at the live rate). A 16 MiB segment (~250 ms of packets) and a deep port
  queue absorb that; it stays small enough for a container's 64 MB /dev/shm.
  UDP is restricted to the loopback interface: DDS traffic can never reach the LAN.
  Readers: Fast DDS caps a DataReader at 5000 held samples whatever the ROS depth asks
  (measured: 9000 packets published into the recorder's depth-20000 subscription while it
  did not spin, 5000 recorded), so a recorder could absorb only 5 s of 1 ms packets and a
  10x burst on a slow machine lost packets. The default reader profile lifts the cap to
  20 000; KEEP_LAST depth still bounds every ordinary subscription (10 or so), and
  samples are allocated on demand.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>evspec_shm</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
        <port_queue_capacity>4096</port_queue_capacity>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>evspec_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <sendBufferSize>8388608</sendBufferSize>
        <receiveBufferSize>8388608</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <data_reader profile_name="evspec_reader" is_default_profile="true">
      <topic>
        <resourceLimitsQos>
          <max_samples>20000</max_samples>
          <max_instances>1</max_instances>
          <max_samples_per_instance>20000</max_samples_per_instance>
          <allocated_samples>100</allocated_samples>
        </resourceLimitsQos>
      </topic>
    </data_reader>
    <participant profile_name="evspec_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>evspec_shm</transport_id>
          <transport_id>evspec_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>

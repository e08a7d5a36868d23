<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile of flat_registration_node (applied by its entry point unless FASTRTPS_DEFAULT_PROFILES_FILE or
  FASTDDS_DEFAULT_PROFILES_FILE is set; docs/dds.md). Point clouds of a real LiDAR (1-13 MB) published best effort
  by another process on this host are lost in the publisher's 512 KiB shared-memory segment, which the reader cannot
  enlarge. This profile leaves shared memory out, so that publishers send over UDP, and asks for a 32 MiB UDP
  receive buffer, which holds several such clouds; the kernel caps it at net.core.rmem_max (the node warns).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>flat_ros_udp</transport_id>
        <type>UDPv4</type>
        <receiveBufferSize>33554432</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="flat_ros" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>flat_ros_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>

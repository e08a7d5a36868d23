<?xml version="1.0" encoding="UTF-8"?>
<!--
  config/fastdds.xml for ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST. With that range rmw_fastrtps adds a shared-memory
  transport to any profile, which brings the lost best-effort clouds back; so the entry point runs the node with
  SYSTEM_DEFAULT and this profile, which discovers as LOCALHOST does: no multicast, unicast announcements to
  127.0.0.1 for up to 32 participants on this host (docs/dds.md).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>flat_ros_udp</transport_id>
        <type>UDPv4</type>
        <receiveBufferSize>33554432</receiveBufferSize>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="flat_ros_localhost" is_default_profile="true">
      <rtps>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4/>
            </locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator>
              <udpv4>
                <address>127.0.0.1</address>
              </udpv4>
            </locator>
          </initialPeersList>
        </builtin>
        <userTransports>
          <transport_id>flat_ros_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>

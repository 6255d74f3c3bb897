<?xml version="1.0" encoding="UTF-8" ?>
<!-- nmr_formation's Fast DDS profile across hosts (`nmr-formation run --host NAME`; nmr_formation.network).

     As fastdds_loopback.xml, but user data over UDPv4 on every interface of the host (Fast DDS announces
     each interface address as a locator) instead of loopback only, and still never shared memory (the
     reason is in fastdds_loopback.xml).  Discovery is SIMPLE (multicast 239.255.0.1, ROS_AUTOMATIC_DISCOVERY_RANGE
     =SUBNET) unless ROS_DISCOVERY_SERVER names a Fast DDS discovery server: this profile sets no discovery
     protocol, so the environment variable applies.

     Lease: a participant that stops announcing itself (a host that crashed or fell off the network) is
     dropped from the graph after 5 s (Fast DDS: 20 s), so `run` names a lost host within seconds.  Set
     FASTRTPS_DEFAULT_PROFILES_FILE yourself to use another profile (e.g. to restrict the interfaces). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>nmr_formation_udpv4</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="nmr_formation_lan_udp" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>nmr_formation_udpv4</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <initialAnnouncements><count>20</count><period><sec>0</sec><nanosec>100000000</nanosec></period></initialAnnouncements>
          <leaseDuration><sec>5</sec></leaseDuration>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="nmr_formation_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>

<?xml version="1.0" encoding="UTF-8" ?>
<!-- nmr_formation's default Fast DDS profile (nmr_formation.orchestrator.use_fleet_transport).

     User data over UDP on the loopback interface only: no shared-memory locators.  With
     ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps (Jazzy) registers Fast DDS's shared-memory
     transport whatever FASTDDS_BUILTIN_TRANSPORTS says, and then a process that is frozen or killed
     while it holds the lock of a shared-memory port holds every participant of the domain up for
     about 1 s (the whole fleet publishes nothing).  Listening only on this UDP locator, no participant
     opens a shared-memory port, so none is ever sent to.  Set FASTRTPS_DEFAULT_PROFILES_FILE (or
     FASTDDS_DEFAULT_PROFILES_FILE) yourself to use another profile. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="nmr_formation_loopback_udp" is_default_profile="true">
    <rtps>
      <defaultUnicastLocatorList>
        <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
      </defaultUnicastLocatorList>
    </rtps>
  </participant>
</profiles>

<?xml version="1.0" encoding="UTF-8" ?>
<!-- nmr_formation's default Fast DDS profile (nmr_formation.orchestrator.use_fleet_transport).

     User data over UDP on the loopback interface only: no shared-memory locators.  With
     ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps (Jazzy) registers Fast DDS's shared-memory
     transport whatever FASTDDS_BUILTIN_TRANSPORTS says, and then a process that is frozen or killed
     while it holds the lock of a shared-memory port holds every participant of the domain up for
     about 1 s (the whole fleet publishes nothing).  Listening only on this UDP locator, no participant
     opens a shared-memory port, so none is ever sent to.  Set FASTRTPS_DEFAULT_PROFILES_FILE (or
     FASTDDS_DEFAULT_PROFILES_FILE) yourself to use another profile.

     Discovery: 20 initial announcements 100 ms apart (Fast DDS: 5) and one every 1 s after (3 s).  With
     15 processes starting at once on 2 cores, pairs of participants that missed each other in the
     initial burst otherwise met only at the next 3 s announcement: `nmr-formation run` waits until every
     node reports its subscriptions matched, which took 3.9-5.5 s in output feedback and 2.6-3.0 s with
     these settings (4-6 runs each).

     Writers send a heartbeat every 50 ms (Fast DDS: 3 s).  A sample lost on the way (a full socket
     buffer while the reader was descheduled) is repaired after the writer's next heartbeat, and only if
     it is still in the writer's history: the nodes' publishers keep 100 samples, 1 s at 100 Hz
     (nodes.common.PUBLISHER_QOS).  With the 3 s default such a sample was lost for good (seen: 2 of
     18,785 messages missing from a recording, once in 7 bench runs); with 50 ms and a 10-sample history
     (0.1 s) still now and then (1-2 messages in 3 of 8 bench_stack runs in output feedback). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="nmr_formation_loopback_udp" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements><count>20</count><period><sec>0</sec><nanosec>100000000</nanosec></period></initialAnnouncements>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
      <defaultUnicastLocatorList>
        <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
      </defaultUnicastLocatorList>
    </rtps>
  </participant>
  <data_writer profile_name="nmr_formation_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>

<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The DDS transport of the stack on one machine (Fast DDS, the Jazzy default rmw): UDPv4 on
  the loopback interface only, no shared memory. tools/env.sh and the tests select it with
  ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT and FASTRTPS_DEFAULT_PROFILES_FILE set to this
  file (under LOCALHOST rmw_fastrtps adds transports of its own, shared memory among them).
  Why no shared memory: before a process first sends to another's port, that transport checks the port's health, and the check can sleep a third of
  its 1000 ms timeout inside publish(), which stops a control loop for 333 ms
  (docs/design-decisions.md, "DDS transport").
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>exo_loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
      <!-- participants of one domain on this machine that discovery probes for (rmw_fastrtps's LOCALHOST value) -->
      <maxInitialPeersRange>32</maxInitialPeersRange>
      <!-- 4 MiB per receiving socket (the system default is 208 KiB, a tenth of a second of the
           recorder's traffic): a reader whose process is not scheduled for a while (the recorder
           beside a real-time loop) finds its datagrams queued rather than dropped. The kernel caps
           it at net.core.rmem_max (docs/design-decisions.md, "DDS transport"). -->
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="exo_loopback" is_default_profile="true">
    <rtps>
      <builtin>
        <initialPeersList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </initialPeersList>
      </builtin>
      <userTransports>
        <transport_id>exo_loopback_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>

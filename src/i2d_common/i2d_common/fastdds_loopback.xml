<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of the Imagine-2-Drive stack (NOTES.md section 2).
     Every participant binds to 127.0.0.1 (UDPv4) and shared memory only, never to another
     interface; announcements are frequent so a process started late is discovered within ~0.3 s.
     Applied by i2d_common.dds through FASTRTPS_DEFAULT_PROFILES_FILE. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>i2d_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>i2d_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="i2d_loopback_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>i2d_udp_loopback</transport_id>
        <transport_id>i2d_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>250000000</nanosec>
          </leaseAnnouncement>
          <initialAnnouncements>
            <count>10</count>
            <period>
              <sec>0</sec>
              <nanosec>100000000</nanosec>
            </period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>

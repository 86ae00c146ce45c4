<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for large point clouds over best effort on one host.

  Fast DDS's default shared-memory segment is 512 KB per participant: a publisher whose previous
  scan is still being read has no room for the next one and, over best effort, drops it. This
  profile gives every participant of the process a 16 MB segment (UDP stays for other hosts).
  Load it in the publisher's process (the LiDAR driver, `pointdifformer play`), before it starts:

    export FASTDDS_DEFAULT_PROFILES_FILE=/path/to/pointdifformer_ros/config/fastdds_large_scans.xml
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>shm_16mb</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="pointdifformer_large_scans" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>shm_16mb</transport_id>
          <transport_id>udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>

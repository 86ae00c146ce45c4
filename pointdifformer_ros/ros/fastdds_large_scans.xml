<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for large point clouds over best effort on one host.

  Fast DDS's default shared-memory segment is 512 KB per process: a multi-megabyte scan does not fit
  and goes over UDP fragments, and a smaller one finds the segment still holding the scan before;
  over best effort either is lost (half of a KITTI bag's 2 MB scans at 10 Hz, measured). This
  profile gives every participant of the process a 16 MB segment (UDP stays, for other hosts).
  `pointdifformer play` loads it unless FASTDDS_DEFAULT_PROFILES_FILE is set. For another
  publisher (a LiDAR driver), set it in that process's environment before it starts:

    export FASTDDS_DEFAULT_PROFILES_FILE=$(pointdifformer dds-profile)
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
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

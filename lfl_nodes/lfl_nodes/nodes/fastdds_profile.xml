<?xml version="1.0" encoding="UTF-8"?>
<!-- Loaded by every process the project starts (nodes/common.py, scripts/env.sh) unless the user
     names their own Fast DDS profile. Only the participant lease changes: Fast DDS's default (20 s)
     keeps a killed reader matched for that long, and reliable publishers wait for its
     acknowledgements meanwhile. Discovery range, transports and peers stay as ROS sets them. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="lfl_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>5</sec></leaseDuration>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>

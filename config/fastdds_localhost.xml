<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for processes on one machine (exported as FASTDDS_DEFAULT_PROFILES_FILE
  by scripts/ros_env.sh). A participant announces itself every 250 ms instead of the
  default 3 s, so that a newly started node is matched well under a second later; and a
  participant that stopped announcing (a crashed node) is dropped from the graph after
  5 s instead of the default 20 s (run_episodes gives up a pair whose simulator or policy
  has left the graph: tests/test_ros_run_episodes_liveness.py).
  Use together with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID per run.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <participant profile_name="case_localhost_participant" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <leaseDuration>
              <sec>5</sec>
              <nanosec>0</nanosec>
            </leaseDuration>
            <leaseAnnouncement>
              <sec>0</sec>
              <nanosec>250000000</nanosec>
            </leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>

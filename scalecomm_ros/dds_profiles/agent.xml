<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The DDS participant of an agent process (scalecomm_ros.domain.use_agent_dds_profile): Fast DDS's
  defaults, except that the participant's readers never match its own writers. An agent host
  broadcasts each of its robots' latent messages and reads everyone's on the same topic; without
  this, DDS hands every one of its own broadcasts back to it, to be deserialized and recognised
  (64 a step at 64 robots a host). Its own robots hear each other inside the process.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="scalecomm_agent" is_default_profile="true">
    <rtps>
      <propertiesPolicy>
        <properties>
          <property>
            <name>fastdds.ignore_local_endpoints</name>
            <value>true</value>
          </property>
        </properties>
      </propertiesPolicy>
    </rtps>
  </participant>
</profiles>

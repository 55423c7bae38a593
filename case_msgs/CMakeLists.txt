cmake_minimum_required(VERSION 3.20)
project(case_msgs)

if(CMAKE_COMPILER_IS_GNUCXX OR CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  add_compile_options(-Wall -Wextra -Wpedantic)
endif()

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Action.msg"
  "msg/AgentReady.msg"
  "msg/Counters.msg"
  "msg/EpisodeGoal.msg"
  "msg/EpisodeResult.msg"
  "msg/Observation.msg"
  "msg/ReferenceTrajectory.msg"
  "msg/Waypoint.msg"
  "msg/WorldState.msg"
  "srv/GetEpisodeResult.srv"
  "srv/GetReference.srv"
  "srv/GetWaypoint.srv"
  "srv/ResetEpisode.srv"
  DEPENDENCIES builtin_interfaces std_msgs sensor_msgs
)

# Workaround for the ROS 2 PyPI wheels (ros-*): their
# share/*/cmake/*__rosidl_generator_pyExport.cmake files name the include folders of the
# wheel build host (/opt/python/cp311-cp311/...), which makes CMake stop at generate time
# with "includes non-existent path". scripts/setup_env.sh rewrites those files in the
# venv; this is a fallback for a venv where that was not done. It only removes entries
# that start with /opt/python/ AND do not exist, so on a standard ROS 2 install (where no
# such entry exists) it changes nothing. IMPORTED_TARGETS needs CMake >= 3.21.
if(CMAKE_VERSION VERSION_GREATER_EQUAL 3.21)
  get_property(_case_imported DIRECTORY PROPERTY IMPORTED_TARGETS)
  foreach(_tgt IN LISTS _case_imported)
    get_target_property(_incs ${_tgt} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _incs)
      continue()
    endif()
    set(_kept "")
    set(_changed FALSE)
    foreach(_inc IN LISTS _incs)
      if(_inc MATCHES "^/opt/python/" AND NOT EXISTS "${_inc}")
        set(_changed TRUE)
      else()
        list(APPEND _kept "${_inc}")
      endif()
    endforeach()
    if(_changed)
      set_target_properties(${_tgt} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
    endif()
  endforeach()
endif()

ament_export_dependencies(rosidl_default_runtime)
ament_package()

# tf2_msgs/TFMessage for the PyPI-only ROS 2 Jazzy install (see interfaces/README.md).
cmake_minimum_required(VERSION 3.16)
project(tf2_msgs NONE)
enable_language(C CXX)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(Python3 REQUIRED COMPONENTS Interpreter Development)
find_package(geometry_msgs REQUIRED)

# The PyPI geometry_msgs (and its dependencies') exports name the Python include directory of
# the machine that built the wheels; point them at this machine's.
foreach(dep geometry_msgs std_msgs builtin_interfaces service_msgs)
  if(TARGET ${dep}::${dep}__rosidl_generator_py)
    set_target_properties(${dep}::${dep}__rosidl_generator_py PROPERTIES
      INTERFACE_INCLUDE_DIRECTORIES "${Python3_INCLUDE_DIRS}")
  endif()
endforeach()

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()

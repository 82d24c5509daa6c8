# The PyPI ROS 2 wheels export `<pkg>::<pkg>__rosidl_generator_py` targets whose
# INTERFACE_INCLUDE_DIRECTORIES name directories of the machine that built the
# wheels (a /opt/python/... Python include and a numpy include). CMake refuses
# imported targets with non-existent include directories at generate time, so
# drop the entries that do not exist here. On a normal ROS install every entry
# exists and this changes nothing. Include after the find_package calls.
get_directory_property(_imported IMPORTED_TARGETS)
foreach(_target IN LISTS _imported)
  if(_target MATCHES "__rosidl_generator_py$")
    get_target_property(_dirs "${_target}" INTERFACE_INCLUDE_DIRECTORIES)
    if(_dirs)
      set(_kept "")
      foreach(_dir IN LISTS _dirs)
        # Keep generator expressions and directories that exist.
        if(_dir MATCHES "^\\$<" OR EXISTS "${_dir}")
          list(APPEND _kept "${_dir}")
        else()
          message(STATUS "${PROJECT_NAME}: dropping non-existent include dir of ${_target}: ${_dir}")
        endif()
      endforeach()
      set_target_properties("${_target}" PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_kept}")
    endif()
  endif()
endforeach()

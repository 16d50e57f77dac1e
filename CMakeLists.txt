# opspace_core: the compiled real-time core (servo cycle, emulator SYNC path, coefficient set),
# one nanobind extension module built by scikit-build-core during `pip install` (Makefile).
cmake_minimum_required(VERSION 3.18)
project(opspace_core LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)  # without it pinocchio's templates run ~5x slower
endif()

find_package(Python 3.11 COMPONENTS Interpreter Development.Module REQUIRED)
# pinocchio, Eigen, boost and their CMake configs come in the cmeel wheels of the venv
execute_process(COMMAND "${Python_EXECUTABLE}" -m cmeel cmake
                OUTPUT_VARIABLE CMEEL_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE ERROR_QUIET)
execute_process(COMMAND "${Python_EXECUTABLE}" -m nanobind --cmake_dir
                OUTPUT_VARIABLE nanobind_ROOT OUTPUT_STRIP_TRAILING_WHITESPACE)
list(APPEND CMAKE_PREFIX_PATH "${CMEEL_PREFIX}")
find_package(nanobind CONFIG REQUIRED)
find_package(pinocchio REQUIRED)

file(GLOB CORE_SOURCES CONFIGURE_DEPENDS core/src/*.cpp)
# NOMINSIZE: nanobind would add -Os after -O3 (pinocchio and Eigen then run ~3x slower); NOSTRIP:
# the symbols stay, so that perf names the hot paths
nanobind_add_module(opspace_core NB_STATIC NOMINSIZE NOSTRIP ${CORE_SOURCES})
target_include_directories(opspace_core PRIVATE core/include)
target_link_libraries(opspace_core PRIVATE pinocchio::pinocchio_default)
# IEEE arithmetic as written: no FMA contraction, no -ffast-math (the Python oracles and the
# lockstep reports compare to the last bits); generic x86-64, so the wheel runs on any host
target_compile_options(opspace_core PRIVATE -ffp-contract=off -Wall -Wextra -Wno-unused-parameter)
# libpinocchio and its dependencies: in the venv's cmeel prefix, beside the module
set_target_properties(opspace_core PROPERTIES INSTALL_RPATH "$ORIGIN/cmeel.prefix/lib")
install(TARGETS opspace_core LIBRARY DESTINATION .)

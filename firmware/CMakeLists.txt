# IRHS sensor firmware module: parameter store, camera model, UDS service (see PROTOCOL.md).
#   -DIRHS_SANITIZE=ON   AddressSanitizer + UndefinedBehaviorSanitizer (no recovery) for the tests
# Targets: irhsfw (shared library for the Python simulator, libirhsfw.so), irhsfw_static (tests),
# irhsfw_float (the camera model in single precision, for its own golden test).
cmake_minimum_required(VERSION 3.16)
project(irhs_firmware C)

option(IRHS_SANITIZE "Build with ASan and UBSan" OFF)
option(IRHS_BUILD_TESTS "Build the C tests" ON)

set(CMAKE_C_STANDARD 99)
set(CMAKE_C_STANDARD_REQUIRED ON)
set(CMAKE_C_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)

set(IRHS_WARN -std=c99 -Wall -Wextra -Werror -pedantic -Wshadow -Wconversion -Wno-sign-conversion)
if(IRHS_SANITIZE)
  set(IRHS_SAN -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer)
  add_compile_options(-O1)  # ASan's advice; keeps the exhaustive tests fast
  add_compile_options(${IRHS_SAN})
  add_link_options(${IRHS_SAN})
endif()

set(IRHS_SOURCES src/crypto.c src/block.c src/camera.c src/ramflash.c src/store.c src/unit.c)

add_library(irhsfw_static STATIC ${IRHS_SOURCES})
target_include_directories(irhsfw_static PUBLIC include)
target_compile_options(irhsfw_static PRIVATE ${IRHS_WARN})
target_link_libraries(irhsfw_static PUBLIC m)

add_library(irhsfw SHARED ${IRHS_SOURCES})
target_include_directories(irhsfw PUBLIC include)
target_compile_options(irhsfw PRIVATE ${IRHS_WARN})
target_link_libraries(irhsfw PUBLIC m)

add_library(irhsfw_float STATIC ${IRHS_SOURCES})
target_include_directories(irhsfw_float PUBLIC include)
target_compile_definitions(irhsfw_float PUBLIC IRHS_REAL_FLOAT)
target_compile_options(irhsfw_float PRIVATE ${IRHS_WARN})
target_link_libraries(irhsfw_float PUBLIC m)

if(IRHS_BUILD_TESTS)
  enable_testing()
  set(GOLDEN ${CMAKE_CURRENT_SOURCE_DIR}/tests/golden/vectors_v1.txt)
  function(irhs_test name lib)
    add_executable(${name} tests/${name}.c tests/testutil.c)
    target_link_libraries(${name} PRIVATE ${lib})
    target_compile_options(${name} PRIVATE ${IRHS_WARN})
  endfunction()

  irhs_test(test_crypto irhsfw_static)
  add_test(NAME crypto COMMAND test_crypto)

  irhs_test(test_golden irhsfw_static)
  add_test(NAME golden_double COMMAND test_golden ${GOLDEN})
  add_executable(test_golden_float tests/test_golden.c tests/testutil.c)
  target_link_libraries(test_golden_float PRIVATE irhsfw_float)
  target_compile_options(test_golden_float PRIVATE ${IRHS_WARN})
  add_test(NAME golden_float COMMAND test_golden_float ${GOLDEN})

  irhs_test(test_powercut irhsfw_static)
  add_test(NAME powercut_exhaustive COMMAND test_powercut ${GOLDEN})
  # the printed count must say 0 bad outcomes, and the summary 0 failed checks
  set_tests_properties(powercut_exhaustive PROPERTIES
    PASS_REGULAR_EXPRESSION "bad outcomes 0\n.*test_powercut: [0-9]+ checks, 0 failed")

  irhs_test(test_uds irhsfw_static)
  add_test(NAME uds COMMAND test_uds ${GOLDEN})

  irhs_test(test_fuzz irhsfw_static)
  add_test(NAME fuzz_100k COMMAND test_fuzz ${GOLDEN} 100000)
  set_tests_properties(fuzz_100k PROPERTIES
    PASS_REGULAR_EXPRESSION "; 0 invariant violations\n.*test_fuzz: [0-9]+ checks, 0 failed")
endif()

# Host benchmark of the camera model (bench/bench_firmware.py runs it from the release tree).
add_executable(bench_camera bench/bench_camera.c)
target_link_libraries(bench_camera PRIVATE irhsfw_static)
target_compile_options(bench_camera PRIVATE ${IRHS_WARN})
add_executable(bench_camera_float bench/bench_camera.c)
target_link_libraries(bench_camera_float PRIVATE irhsfw_float)
target_compile_options(bench_camera_float PRIVATE ${IRHS_WARN})

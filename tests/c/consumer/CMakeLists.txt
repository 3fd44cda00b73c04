# A downstream project: find the installed package and link the example against both targets.
cmake_minimum_required(VERSION 3.16)
project(osis_consumer C)
find_package(osis 0.1 REQUIRED)
add_executable(consumer_shared ${OSIS_EXAMPLE})
target_link_libraries(consumer_shared PRIVATE osis::osis)
add_executable(consumer_static ${OSIS_EXAMPLE})
target_link_libraries(consumer_static PRIVATE osis::osis_static)

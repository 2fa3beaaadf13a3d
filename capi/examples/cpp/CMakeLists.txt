# The C++ controller example against an installed libworldtokens (capi/install.sh):
#   cmake -S capi/examples/cpp -B build -DCMAKE_PREFIX_PATH=<prefix> && cmake --build build
cmake_minimum_required(VERSION 3.16)
project(worldtokens_controller LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(worldtokens 0.1 REQUIRED)
find_package(Threads REQUIRED)
add_executable(controller controller.cpp)
target_compile_options(controller PRIVATE -Wall -Wextra -Werror -pedantic)
target_link_libraries(controller PRIVATE worldtokens::worldtokens Threads::Threads)

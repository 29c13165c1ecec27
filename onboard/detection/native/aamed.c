/* Hot loops in C, loaded with ctypes (see sewerdrone/native.py). No Python API is used. */
#include <stdint.h>

int sd_abi_version(void) { return 1; }

/* Callgrind client requests for Python (bench/instructions.py loads this through ctypes):
 * zero the counters before the frames and dump them after, so the dump holds exactly the
 * frames, on every thread.  Outside valgrind each request is a few no-op instructions. */
#include <valgrind/callgrind.h>

void cg_zero(void) { CALLGRIND_ZERO_STATS; }

void cg_dump(const char *reason) { CALLGRIND_DUMP_STATS_AT(reason); }

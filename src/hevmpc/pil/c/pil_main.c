/* pil_main.c: the PIL harness, the same for every controller.
 * stdin: requests, stdout: replies (protocol in pil_protocol.h), stderr: diagnostics. */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "pil_controller.h"

static double request[PIL_REQUEST_DOUBLES];
static double reply[PIL_REPLY_DOUBLES];
static pil_obs observation;
volatile int pil_phase;
int *volatile pil_null_pointer;
volatile unsigned long pil_spin;

/* Markers of the controller call in QEMU's instruction log: distinct bodies, never inlined. */
__attribute__((noinline)) void pil_mark_begin(void) { pil_phase = 1; }
__attribute__((noinline)) void pil_mark_end(void) { pil_phase = 2; }

static int read_full(void *buffer, size_t size)
{
    char *p = buffer;
    while (size > 0) {
        ssize_t n = read(0, p, size);
        if (n == 0) return 0;
        if (n < 0) {
            if (errno == EINTR) continue;
            return 0;
        }
        p += n;
        size -= (size_t)n;
    }
    return 1;
}

static int write_full(const void *buffer, size_t size)
{
    const char *p = buffer;
    while (size > 0) {
        ssize_t n = write(1, p, size);
        if (n < 0) {
            if (errno == EINTR) continue;
            return 0;
        }
        p += n;
        size -= (size_t)n;
    }
    return 1;
}

static double elapsed_us(const struct timespec *t0, const struct timespec *t1)
{
    return (double)(t1->tv_sec - t0->tv_sec) * 1e6 + (double)(t1->tv_nsec - t0->tv_nsec) * 1e-3;
}

/* HEVMPC_PIL_FAULT=crash@K or stall@K: fault at the K-th step command (test hook). */
static int fault_kind;
static long fault_step = -1;

static void read_fault(void)
{
    const char *spec = getenv("HEVMPC_PIL_FAULT");
    const char *at;
    if (spec == NULL || (at = strchr(spec, '@')) == NULL) return;
    if (strncmp(spec, "crash", 5) == 0) fault_kind = 1;
    else if (strncmp(spec, "stall", 5) == 0) fault_kind = 2;
    fault_step = strtol(at + 1, NULL, 10);
}

static void inject_fault(void)
{
    if (fault_kind == 1) {
        fprintf(stderr, "pil: injected crash at step %ld\n", fault_step);
        fflush(stderr);
        *pil_null_pointer = 1;
    } else if (fault_kind == 2) {
        fprintf(stderr, "pil: injected stall at step %ld\n", fault_step);
        fflush(stderr);
        for (;;) ++pil_spin;
    }
}

int main(void)
{
    double hello[PIL_HELLO_DOUBLES] = {PIL_MAGIC, PIL_VERSION, PIL_HORIZON, PIL_REQUEST_DOUBLES,
                                       PIL_REPLY_DOUBLES, PIL_STATE_DOUBLES, 0, 0};
    pil_decision decision;
    struct timespec t0, t1;
    long steps = 0;

    read_fault();
    pil_controller_reset();
    if (!write_full(hello, sizeof hello)) return 1;
    for (;;) {
        int command;
        if (!read_full(request, sizeof request)) return 0;
        command = (int)request[0];
        if (command == PIL_CMD_QUIT) return 0;
        memset(reply, 0, sizeof reply);
        reply[PIL_REPLY_STATUS] = PIL_STATUS_OK;
        if (command == PIL_CMD_RESET) {
            pil_controller_reset();
        } else if (command == PIL_CMD_STEP || command == PIL_CMD_STEP_WITH_STATE) {
            memcpy(&observation, request + 1, sizeof observation);
            if (command == PIL_CMD_STEP_WITH_STATE) {
                pil_controller_set_state(request + 1 + PIL_OBSERVATION_DOUBLES);
            }
            if (steps == fault_step) inject_fault();
            memset(&decision, 0, sizeof decision);
            clock_gettime(CLOCK_MONOTONIC, &t0);
            pil_mark_begin();
            pil_controller_step(&observation, &decision);
            pil_mark_end();
            clock_gettime(CLOCK_MONOTONIC, &t1);
            reply[PIL_REPLY_U] = decision.u;
            reply[PIL_REPLY_FALLBACK] = decision.fallback;
            reply[PIL_REPLY_ELAPSED_US] = elapsed_us(&t0, &t1);
            reply[PIL_REPLY_SOURCE] = decision.source;
            reply[PIL_REPLY_REASON] = decision.reason;
            reply[PIL_REPLY_ITERATIONS] = decision.iterations;
            reply[PIL_REPLY_ENGINE] = decision.engine;
            ++steps;
        } else {
            reply[PIL_REPLY_STATUS] = PIL_STATUS_UNKNOWN_COMMAND;
        }
        pil_controller_get_state(reply + PIL_REPLY_HEADER_DOUBLES);
        if (!write_full(reply, sizeof reply)) return 1;
    }
}

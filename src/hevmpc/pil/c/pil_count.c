/* pil_count.c: per-step instruction counts from QEMU's -d nochain,in_asm,exec log.
 * Runs on the host (hevmpc.pil.counting builds it). Usage:
 *   pil_count BEGIN_LO BEGIN_HI END_LO END_HI HARNESS_LO HARNESS_HI OWN_LO OWN_HI < log
 * (hexadecimal, half-open ranges). Prints "total own" for each marked step.
 *
 * The log has, for every translation block QEMU translates, its disassembly ("IN:", one line
 * per guest instruction, then a blank line), followed at once by the block's first execution;
 * and a line per executed block ("Trace N: HOST [FLAGS/PC/...]", with -d nochain every block
 * execution, chained or not). A block's instruction count is read from its disassembly and kept
 * under its host code address, which every later "Trace" of it names. A block stopped before it
 * ran ("Stopped execution of TB chain before HOST") is taken back. Anything unexpected (a
 * disassembly line out of sequence or not an instruction, a block executed but never seen
 * translated) is an error: exit status 3 once the log is read to its end. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define TABLE_BITS 20
#define TABLE_SIZE (1UL << TABLE_BITS)

static unsigned long long keys[TABLE_SIZE]; /* a block's host code address; 0: free slot */
static unsigned long long sizes[TABLE_SIZE]; /* its guest instructions */
static unsigned long long blocks, errors;

static unsigned long long parse(const char *s) { return strtoull(s, NULL, 16); }

static void error(unsigned long long line_number, const char *what, const char *line)
{
    if (++errors <= 5) fprintf(stderr, "pil_count: line %llu: %s: %s", line_number, what, line);
}

/* the slot of a block, inserted if asked; NULL if absent or the table is full */
static unsigned long long *slot(unsigned long long key, int insert)
{
    unsigned long i = (unsigned long)((key * 0x9E3779B97F4A7C15ULL) >> (64 - TABLE_BITS));
    while (keys[i] != 0 && keys[i] != key) i = (i + 1) & (TABLE_SIZE - 1);
    if (keys[i] == 0) {
        if (!insert || blocks >= TABLE_SIZE / 2) return NULL;
        ++blocks;
        keys[i] = key;
    }
    return &sizes[i];
}

static int is_hex(char c)
{
    return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f') || (c >= 'A' && c <= 'F');
}

/* "0xADDR:  HHHH HHHH  mnemonic...": the instruction's address and size in bytes (0: not one) */
static unsigned long long instruction(const char *line, unsigned long long *address)
{
    const char *p;
    char *end;
    unsigned long long bytes = 0;
    *address = strtoull(line + 2, &end, 16);
    if (*end != ':') return 0;
    for (p = end + 1; *p == ' '; ++p) {}
    for (;;) {
        const char *q = p;
        while (is_hex(*q)) ++q;
        if (q - p != 4 && q - p != 8) return 0;
        bytes += (unsigned long long)(q - p) / 2;
        if (q[0] == ' ' && is_hex(q[1]) && q[2] != ' ') { /* one space: another group of bytes */
            p = q + 1;
            continue;
        }
        return q[0] == ' ' && q[1] == ' ' ? bytes : 0;
    }
}

int main(int argc, char **argv)
{
    unsigned long long begin_lo, begin_hi, end_lo, end_hi, harness_lo, harness_hi, own_lo, own_hi;
    unsigned long long total = 0, own = 0, lines = 0, executed = 0, stopped = 0;
    unsigned long long in_block = 0, block_size = 0, block_pc = 0, next = 0;
    unsigned long long last_total = 0, last_own = 0;
    int state = 0; /* 0: outside, 1: in pil_mark_begin, 2: counting */
    int pending = 0; /* a block was just translated: the next "Trace" is its first execution */
    static char line[8192];
    if (argc != 9) {
        fprintf(stderr, "pil_count: 8 addresses expected\n");
        return 2;
    }
    begin_lo = parse(argv[1]); begin_hi = parse(argv[2]);
    end_lo = parse(argv[3]); end_hi = parse(argv[4]);
    harness_lo = parse(argv[5]); harness_hi = parse(argv[6]);
    own_lo = parse(argv[7]); own_hi = parse(argv[8]);
    while (fgets(line, sizeof line, stdin) != NULL) {
        char *p;
        unsigned long long pc, host, n, *size;
        ++lines;
        if (in_block) {
            unsigned long long address, bytes;
            if (line[0] == '\n') { /* end of the disassembly */
                in_block = 0;
                if (block_size == 0) error(lines, "a block without instructions", line);
                pending = 1;
                continue;
            }
            bytes = strncmp(line, "0x", 2) == 0 ? instruction(line, &address) : 0;
            if (bytes == 0 || (block_size > 0 && address != next)) {
                error(lines, "not the next instruction of the block", line);
                continue;
            }
            if (block_size == 0) block_pc = address;
            ++block_size;
            next = address + bytes;
            continue;
        }
        if (strncmp(line, "IN:", 3) == 0) {
            if (pending) error(lines, "a block translated but not executed", line);
            in_block = 1;
            block_size = 0;
            continue;
        }
        if (strncmp(line, "Stopped execution of TB chain before ", 37) == 0) {
            /* the block logged last did not run: take it back (QEMU logs it again when it does) */
            ++stopped;
            total -= last_total;
            own -= last_own;
            last_total = last_own = 0;
            continue;
        }
        /* Trace 0: 0xHOST [FLAGS/PC/...] SYMBOL */
        if (strncmp(line, "Trace ", 6) != 0) continue;
        p = strstr(line, ": 0x");
        if (p == NULL || (p = strchr(line, '[')) == NULL || (p = strchr(p, '/')) == NULL) {
            error(lines, "unreadable", line);
            continue;
        }
        host = strtoull(strstr(line, ": 0x") + 4, NULL, 16);
        pc = strtoull(p + 1, NULL, 16);
        ++executed;
        last_total = last_own = 0;
        if (pending) {
            pending = 0;
            if (pc != block_pc) error(lines, "not the block just translated", line);
            size = slot(host, 1);
            if (size == NULL) {
                error(lines, "too many blocks", line);
                continue;
            }
            *size = block_size;
        } else if ((size = slot(host, 0)) == NULL) {
            error(lines, "a block never seen translated", line);
            continue;
        }
        n = *size;
        if (pc >= begin_lo && pc < begin_hi) {
            state = 1;
            continue;
        }
        if (state == 1) {
            state = 2;
            total = 0;
            own = 0;
        }
        if (state != 2) continue;
        if (pc >= end_lo && pc < end_hi) {
            printf("%llu %llu\n", total, own);
            state = 0;
            continue;
        }
        if (pc >= harness_lo && pc < harness_hi) continue;
        total += n;
        last_total = n;
        if (pc >= own_lo && pc < own_hi) {
            own += n;
            last_own = n;
        }
    }
    fprintf(stderr, "pil_count: %llu log lines, %llu blocks executed, %llu translated, %llu stopped, ",
            lines, executed, blocks, stopped);
    fprintf(stderr, "%llu errors\n", errors);
    return errors ? 3 : 0;
}

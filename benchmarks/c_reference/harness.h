/* The command line that every C reference shares (include after REAL is defined):
 *   EXE INPUT OUTPUT REPEATS
 * INPUT starts with n as one int64; OUTPUT is x_N (n x dof) then the residual (n). The
 * timing line is the caller's JSON object, into which time_solves writes "seconds". */
#ifndef HARNESS_H
#define HARNESS_H
#include <omp.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

/* count values of size bytes from f (64 bytes of slack for vector loads), or exit. */
static void *read_exact(FILE *f, size_t count, size_t size) {
    void *p = malloc(count * size + 64);
    if (!p || fread(p, size, count, f) != count) {
        fprintf(stderr, "short read\n");
        exit(1);
    }
    return p;
}

/* Check the arguments, open INPUT and read n; exits with a message on any failure. */
static FILE *open_input(int argc, char **argv, int64_t *n) {
    if (argc != 4) {
        fprintf(stderr, "usage: %s INPUT OUTPUT REPEATS\n", argv[0]);
        exit(2);
    }
    FILE *f = fopen(argv[1], "rb");
    if (!f) { perror(argv[1]); exit(1); }
    if (fread(n, sizeof *n, 1, f) != 1) { fprintf(stderr, "short read\n"); exit(1); }
    return f;
}

/* One warm-up run (page faults, thread start), then REPEATS timed ones, printed as
 * "seconds": [...] (the caller prints the rest of the JSON object). */
static void time_solves(const char *repeats, void (*run)(void *), void *ctx) {
    int n = atoi(repeats);
    run(ctx);
    printf("\"seconds\": [");
    for (int rep = 0; rep < n; rep++) {
        double t = omp_get_wtime();
        run(ctx);
        printf("%s%.9g", rep ? ", " : "", omp_get_wtime() - t);
    }
    printf("]");
}

/* Write x (count_x values) then res (n values) to OUTPUT; the process's exit status. */
static int write_output(const char *path, const REAL *x, size_t count_x, const REAL *res, size_t n) {
    FILE *o = fopen(path, "wb");
    if (!o) { perror(path); return 1; }
    fwrite(x, sizeof(REAL), count_x, o);
    fwrite(res, sizeof(REAL), n, o);
    fclose(o);
    return 0;
}
#endif

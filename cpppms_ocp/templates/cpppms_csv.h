/* cpppms_csv.h: CSV input and output of the harnesses (written by cpppms-ocp; do
 * not edit). A harness is `harness in.csv out.csv`: a header line, then rows of
 * numbers in; a header line, then one row per input row out. */
#ifndef CPPPMS_CSV_H
#define CPPPMS_CSV_H

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* Parse up to n comma- or space-separated numbers of line into v; returns how many
 * were read. */
static inline int csv_parse(char *line, double *v, int n) {
  int k = 0;
  char *p = line, *end;
  while (k < n) {
    v[k] = strtod(p, &end);
    if (end == p) break;
    ++k;
    p = end;
    while (*p == ',' || *p == ' ') ++p;
  }
  return k;
}

/* Open in.csv and out.csv (argv[1], argv[2]), skip the input's header line, write
 * the output's header line. Returns 0, or 2 after reporting a usage or I/O error. */
static inline int csv_open(int argc, char **argv, const char *header, FILE **in, FILE **out) {
  static char line[1 << 16];
  if (argc != 3) {
    fprintf(stderr, "usage: %s in.csv out.csv\n", argv[0]);
    return 2;
  }
  *in = fopen(argv[1], "r");
  if (!*in) {
    perror(argv[1]);
    return 2;
  }
  *out = fopen(argv[2], "w");
  if (!*out) {
    perror(argv[2]);
    fclose(*in);
    return 2;
  }
  if (!fgets(line, sizeof line, *in)) {
    fclose(*in);
    fclose(*out);
    return 2;
  }
  fprintf(*out, "%s\n", header);
  return 0;
}

/* The next row of exactly n numbers into v: 1, or 0 at the end of the input, or -1
 * after reporting a row of another length (row: the rows read so far). */
static inline int csv_next(FILE *in, double *v, int n, long row) {
  static char line[1 << 16];
  if (!fgets(line, sizeof line, in)) return 0;
  int got = csv_parse(line, v, n);
  if (got != n) {
    fprintf(stderr, "row %ld: expected %d numbers, got %d\n", row + 1, n, got);
    return -1;
  }
  return 1;
}

/* Close both files and report the rows; returns the harness's exit code: 0, or 1
 * when the last csv_next reported an error. */
static inline int csv_close(FILE *in, FILE *out, long rows, int last) {
  fclose(in);
  fclose(out);
  if (last < 0) return 1;
  printf("%ld rows\n", rows);
  return 0;
}

#endif

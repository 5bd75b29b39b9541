/*
 * The candump line parser's fast path, loaded through ctypes by agent/car/io/canlog.py (the
 * Python module around it is empty). It takes the plain form only,
 *
 *     (DIGITS[.DIGITS]) IFACE ID#HEX          or          (DIGITS[.DIGITS]) IFACE ID##F HEX
 *
 * with single spaces, a 3- or 8-digit hex id, an even number of hex digits of a valid length
 * and nothing after them, and the same limits as the numpy layouts of canlog.py (at most 18
 * timestamp digits and a mantissa below 2^53, no error-flag id, no 11-bit id above 0x7FF, an
 * interface name of printable non-blank ASCII). Every other line is left to the numpy and
 * general parsers, unchanged: a line taken here gives the values they would give, and the
 * tests compare the two paths on every log the suite has.
 *
 * Why: the numpy layouts build (lines x width) byte matrices and gather from them a dozen
 * times; a radar that sends every slot every cycle (64 ESR targets) writes eight times the
 * lines of an object list, and reading them was a third of its replay.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>

#define CAN_ERR_FLAG 0x20000000u
#define CAN_EFF_FLAG 0x80000000u
#define CAN_EFF_MASK 0x1FFFFFFFu
#define CAN_SFF_MASK 0x7FFu
#define MAX_NAMES 64
/* The longest plain line: a 64-byte CAN FD frame, an 18-digit time and a 15-character
 * interface name (IFNAMSIZ) make 177 bytes. Longer lines go to the other parsers, which
 * count an over-long line as damaged (canlog.MAX_LINE_CHARS). */
#define MAX_PLAIN_LINE 200

/* 10^0 .. 10^18, exact as doubles (10^22 is the last exact one): the timestamp is the one
 * correctly rounded division mantissa / 10^frac, as in canlog.py. */
static const double POW10[19] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,  1e8, 1e9,
                                 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18};
/* the payload lengths of CAN FD (0..8, 12, 16, 20, 24, 32, 48, 64) */
static int fd_length_ok(int64_t nb)
{
    return nb <= 8 || nb == 12 || nb == 16 || nb == 20 || nb == 24 || nb == 32 || nb == 48 ||
           nb == 64;
}

/* A hex digit's value, -1 for any other byte: a table, since a 64-slot radar's log is
 * mostly hex digits. */
static const int8_t HEX[256] = {
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
     0,  1,  2,  3,  4,  5,  6,  7,  8,  9, -1, -1, -1, -1, -1, -1,
    -1, 10, 11, 12, 13, 14, 15, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, 10, 11, 12, 13, 14, 15, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
    -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1, -1,
};

static inline int hexval(unsigned char c) { return HEX[c]; }

/* One line [p, e) (no newline). Returns 1 and fills the outputs if it is of the plain form. */
static int parse_line(const unsigned char *p, const unsigned char *e, int64_t width, double *t,
                      uint32_t *id, uint8_t *nbytes, uint8_t *fd, uint8_t *data,
                      int64_t *name_lo, int64_t *name_len)
{
    const unsigned char *q = p;
    if (q >= e || *q != '(' || e - p > MAX_PLAIN_LINE)
        return 0;
    q++;
    /* The integer's digits, then a dot and the fraction's: two loops, the dot is not looked
     * for at every digit (the timestamps were a third of the parse). */
    int64_t mant = 0;
    int ndig = 0, frac = -1;
    while (q < e && (unsigned)(*q - '0') <= 9) {
        if (++ndig > 18)
            return 0;
        mant = mant * 10 + (*q - '0');
        q++;
    }
    const int int_dig = ndig;
    if (q < e && *q == '.') {
        q++;
        frac = 0;
        while (q < e && (unsigned)(*q - '0') <= 9) {
            if (++ndig > 18)
                return 0;
            mant = mant * 10 + (*q - '0');
            frac++;
            q++;
        }
    }
    /* ")" then one space; the dot neither first nor last; at least one digit */
    if (q >= e || *q != ')' || ndig < 1 || frac == 0 || (frac > 0 && int_dig == 0))
        return 0;
    if (mant >= ((int64_t)1 << 53))
        return 0;
    q++;
    if (q >= e || *q != ' ')
        return 0;
    q++;
    const unsigned char *name = q;
    while (q < e && *q != ' ') {
        if (*q <= 32 || *q >= 127)
            return 0;
        q++;
    }
    if (q == name || q >= e)
        return 0;
    *name_lo = name - p;
    *name_len = q - name;
    q++; /* the space before the id */
    const unsigned char *idp = q;
    uint64_t v = 0;
    while (q < e && *q != '#') {
        int h = hexval(*q);
        if (h < 0)
            return 0;
        v = v * 16 + (uint64_t)h;
        q++;
    }
    int64_t id_len = q - idp;
    if (q >= e || (id_len != 3 && id_len != 8))
        return 0;
    if (v & CAN_ERR_FLAG)
        return 0;
    if (id_len == 8) {
        v = (v & CAN_EFF_MASK) | CAN_EFF_FLAG;
    } else if (v > CAN_SFF_MASK) {
        return 0;
    }
    q++; /* '#' */
    int is_fd = 0;
    if (q < e && *q == '#') {
        if (q + 1 >= e || q[1] < '0' || q[1] > '9')
            return 0;
        is_fd = 1;
        q += 2;
    }
    int64_t data_len = e - q;
    if (data_len % 2)
        return 0;
    int64_t nb = data_len / 2;
    if (is_fd ? !fd_length_ok(nb) : nb > 8)
        return 0;
    if (nb > width)
        return -1; /* a plain line, wider than the rows: the caller's to widen */
    for (int64_t k = 0; k < nb; k++) {
        int hi = hexval(q[2 * k]), lo = hexval(q[2 * k + 1]);
        if (hi < 0 || lo < 0)
            return 0;
        data[k] = (uint8_t)(hi * 16 + lo);
    }
    *t = (double)mant / POW10[frac > 0 ? frac : 0];
    *id = (uint32_t)v;
    *nbytes = (uint8_t)nb;
    *fd = (uint8_t)is_fd;
    return 1;
}

/*
 * The lines of block[0, n) (whole lines, each ending in '\n'), at most max_lines of them.
 * Per line: starts/ends (the newline's offset), ok, and where ok: t, id, nbytes, fd, the
 * payload in data (width bytes a row, 8 or 64, zero past nbytes) and name, an index into
 * the names met (name_lo/name_len of its first line in the block; a line whose name would
 * be the 65th distinct one is left to the other parsers). Returns the number of lines, -1
 * if there were more than max_lines, or -2 at the first plain line of more than width
 * bytes (the caller parses the block again with 64: classic logs fill rows of 8 only).
 */
int64_t parkagent_candump_block(const unsigned char *block, int64_t n, int64_t max_lines,
                                int64_t width, int64_t *starts, int64_t *ends, uint8_t *ok,
                                double *t,
                                uint32_t *id, uint8_t *nbytes, uint8_t *fd, uint8_t *data,
                                int16_t *name, int64_t *name_lo, int64_t *name_len,
                                int64_t *n_names)
{
    int64_t lines = 0, k_names = 0;
    int16_t last = -1; /* the name of the last line taken */
    const unsigned char *p = block, *end = block + n;
    while (p < end) {
        const unsigned char *nl = memchr(p, '\n', (size_t)(end - p));
        if (nl == NULL)
            break;
        if (lines >= max_lines)
            return -1;
        int64_t i = lines++;
        starts[i] = p - block;
        ends[i] = nl - block;
        ok[i] = 0;
        int64_t lo = 0, len = 0;
        uint8_t *row = data + width * i;
        memset(row, 0, (size_t)width);
        int got = parse_line(p, nl, width, t + i, id + i, nbytes + i, fd + i, row, &lo, &len);
        if (got < 0)
            return -2;
        if (got) {
            const unsigned char *nm = p + lo;
            int16_t found = -1;
            /* the line before's name first: a bus's frames come in runs */
            if (last >= 0 && name_len[last] == len &&
                memcmp(block + name_lo[last], nm, (size_t)len) == 0)
                found = last;
            for (int64_t j = 0; found < 0 && j < k_names; j++) {
                if (name_len[j] == len && memcmp(block + name_lo[j], nm, (size_t)len) == 0) {
                    found = (int16_t)j;
                    break;
                }
            }
            if (found < 0 && k_names < MAX_NAMES) {
                name_lo[k_names] = nm - block;
                name_len[k_names] = len;
                found = (int16_t)k_names++;
            }
            if (found >= 0) {
                last = found;
                name[i] = found;
                ok[i] = 1;
            }
        }
        p = nl + 1;
    }
    *n_names = k_names;
    return lines;
}

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_candump",
    "The candump parser's compiled fast path (called through ctypes: agent.car.io.canlog).", -1,
    NULL,
};

PyMODINIT_FUNC PyInit__candump(void) { return PyModule_Create(&module); }

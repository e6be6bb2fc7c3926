/*
 * dualpath_live.h: the wire layout of the two public services of a dualpath serving
 * instance (`dualpath serve`): camera frames in, decisions out.
 *
 * This header is the layout contract. The Rust definitions are in
 * shared/tensorbus/src/live.rs (`CameraFrameHeader`, `DecisionMessage`); the test
 * shared/tensorbus/tests/c_header.rs compiles this header and checks every size, field
 * offset and constant below against them.
 *
 * Transport: iceoryx2 publish-subscribe. A C client uses iceoryx2's C bindings (iox2_*)
 * with these types, declaring the same type details the Rust side registers (type name,
 * size, alignment), or maps this layout onto the shared memory some other way. Nothing
 * here depends on iceoryx2: it is plain C99.
 *
 *  - "dualpath/<instance>/frames" (client -> pipeline): one sample per camera frame. The
 *    sample's iceoryx2 user header is a dualpath_camera_frame_header (type name
 *    DUALPATH_CAMERA_FRAME_TYPE_NAME, 80 bytes, 8-byte aligned); its payload is the raw
 *    pixels, an iceoryx2 slice of u8 (payload type name "u8", size 1, alignment 1,
 *    dynamic). Write the pixels once, in place, into the loaned sample.
 *  - "dualpath/<instance>/decisions" (pipeline -> clients): one dualpath_decision_message
 *    per frame received, whatever became of it (decided, degraded, dropped as stale);
 *    payload type name DUALPATH_DECISION_TYPE_NAME, 8-byte aligned, no user header
 *    (Rust's unit type, type name "()", size 0, alignment 1).
 *
 * Each service has an event service of the same name: a client notifies "frames" after
 * each frame it sends; the pipeline notifies "decisions" after each decision.
 *
 * Where to find the instance's iceoryx2 config (root path, prefix) and the service names:
 * `<out>/serve.json`, written by `dualpath serve`.
 *
 * All integers are in the machine's native byte order (the services are local shared
 * memory). Timestamps are CLOCK_MONOTONIC nanoseconds, shared by all processes of a
 * machine. Nothing a client sends carries a MAC; the pipeline checks every field.
 */
#ifndef DUALPATH_LIVE_H
#define DUALPATH_LIVE_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* ---- Constants ------------------------------------------------------------------------ */

/* Magic of a camera frame header: the bytes "DPCF" read as a little-endian uint32_t. */
#define DUALPATH_CAMERA_MAGIC 0x46435044u
/* Layout revision of dualpath_camera_frame_header. */
#define DUALPATH_CAMERA_VERSION 1u
/* Magic of a decision message: the bytes "DPDC" read as a little-endian uint32_t. */
#define DUALPATH_DECISION_MAGIC 0x43445044u
/* Layout revision of dualpath_decision_message. */
#define DUALPATH_DECISION_VERSION 1u
/* Largest width or height a camera frame may declare, in pixels. */
#define DUALPATH_MAX_CAMERA_SIDE 16384u
/* Capacity of dualpath_decision_message.record, in bytes. */
#define DUALPATH_DECISION_RECORD_CAP 8192

/* Pixel formats (dualpath_camera_frame_header.pixel_format). */
#define DUALPATH_PIXEL_FORMAT_RGB8 1u  /* 3 bytes a pixel: red, green, blue */
#define DUALPATH_PIXEL_FORMAT_BGR8 2u  /* 3 bytes a pixel: blue, green, red (OpenCV's order) */
#define DUALPATH_PIXEL_FORMAT_RGBA8 3u /* 4 bytes a pixel: red, green, blue, alpha (ignored) */

/* Navigation commands (dualpath_camera_frame_header.command). */
#define DUALPATH_COMMAND_STRAIGHT 0u
#define DUALPATH_COMMAND_LEFT 1u
#define DUALPATH_COMMAND_RIGHT 2u
#define DUALPATH_COMMAND_UNKNOWN 3u

/* iceoryx2 type names: the frames user header and the decisions payload. */
#define DUALPATH_CAMERA_FRAME_TYPE_NAME "dualpath.CameraFrame.v1"
#define DUALPATH_DECISION_TYPE_NAME "dualpath.Decision.v1"

/* Service names: "dualpath/<instance>/frames" and "dualpath/<instance>/decisions". The
 * instance is 1 to 40 ASCII letters, digits and '-'. The _FMT macros are printf formats
 * taking the instance as one %s. */
#define DUALPATH_SERVICE_PREFIX "dualpath/"
#define DUALPATH_FRAMES_SERVICE_SUFFIX "/frames"
#define DUALPATH_DECISIONS_SERVICE_SUFFIX "/decisions"
#define DUALPATH_FRAMES_SERVICE_FMT "dualpath/%s/frames"
#define DUALPATH_DECISIONS_SERVICE_FMT "dualpath/%s/decisions"

/* ---- Types ---------------------------------------------------------------------------- */

/* The user header of one camera frame sample (80 bytes, 8-byte aligned, no padding).
 * The payload holds `height` rows of `stride` bytes each; the last row needs only
 * width * bytes_per_pixel bytes, so the payload must be at least
 * stride * (height - 1) + width * bytes_per_pixel bytes. */
typedef struct {
    uint32_t magic;        /* DUALPATH_CAMERA_MAGIC */
    uint32_t version;      /* DUALPATH_CAMERA_VERSION */
    uint64_t source_id;    /* the client's id, echoed in its decisions */
    uint64_t frame_id;     /* the client's frame id, echoed in the decision */
    uint64_t capture_ns;   /* capture time, CLOCK_MONOTONIC ns; the deadline counts from it */
    double speed_mps;      /* ego speed, m/s */
    double accel_mps2;     /* ego longitudinal acceleration, m/s^2 */
    double yaw_rate_rps;   /* ego yaw rate, rad/s */
    uint32_t command;      /* DUALPATH_COMMAND_*: 0 straight, 1 left, 2 right, 3 unknown */
    uint32_t pixel_format; /* DUALPATH_PIXEL_FORMAT_* */
    uint32_t width;        /* pixels a row, 1..DUALPATH_MAX_CAMERA_SIDE */
    uint32_t height;       /* rows, 1..DUALPATH_MAX_CAMERA_SIDE */
    uint32_t stride;       /* bytes from the start of one row to the next,
                              at least width * bytes_per_pixel */
    uint32_t sequence;     /* frames sent from this source_id, from 1; 0: not counted */
} dualpath_camera_frame_header;

/* One decision, the payload of a decisions sample (8240 bytes, 8-byte aligned; the last
 * 4 bytes are padding). `record` is the decision's JSON line as decisions.jsonl has it
 * (with source_id, frame_id, capture_ns and decided_ns); the fixed fields repeat what a
 * client needs without parsing it. Check magic and version, and that
 * record_len <= DUALPATH_DECISION_RECORD_CAP, before reading the record. */
typedef struct {
    uint32_t magic;      /* DUALPATH_DECISION_MAGIC */
    uint32_t version;    /* DUALPATH_DECISION_VERSION */
    uint64_t source_id;  /* the client's id from the frame header */
    uint64_t frame_id;   /* the client's frame id */
    uint64_t capture_ns; /* the frame's capture time, CLOCK_MONOTONIC ns */
    uint64_t decided_ns; /* when the pipeline decided it, CLOCK_MONOTONIC ns */
    uint32_t record_len; /* bytes of `record` in use */
    uint8_t record[DUALPATH_DECISION_RECORD_CAP]; /* UTF-8 JSON, record_len bytes; no NUL terminator */
} dualpath_decision_message;

#if defined(__STDC_VERSION__) && __STDC_VERSION__ >= 201112L
_Static_assert(sizeof(dualpath_camera_frame_header) == 80, "dualpath_camera_frame_header is 80 bytes");
_Static_assert(sizeof(dualpath_decision_message) == 8240, "dualpath_decision_message is 8240 bytes");
#endif

#ifdef __cplusplus
}
#endif

#endif /* DUALPATH_LIVE_H */

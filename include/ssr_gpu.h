/*
 * ssr_gpu.h: the C ABI of ssr-gpu, the GPU inference engine for the SSR driving model.
 *
 * Build the library with `cargo build --release` (target/release/libssr_gpu.so and
 * libssr_gpu.a), then compile against this header:
 *
 *     cc  app.c   -Iinclude -Ltarget/release -lssr_gpu -Wl,-rpath,$PWD/target/release
 *     c++ app.cpp -Iinclude -Ltarget/release -lssr_gpu -Wl,-rpath,$PWD/target/release
 *
 * Use: one engine per weights file (it holds the device, the pipelines and the weights), one
 * session per stream of frames (it holds the previous frame's BEV), one ssr_session_run per frame.
 *
 * Errors: every function that can fail returns 0 (SSR_OK) on success and one of the nonzero
 * SSR_ERR_* codes below on failure; ssr_last_error() then says what went wrong. No input makes a
 * function crash or unwind into the caller: NULL pointers, bad strings and bad values are errors,
 * and an internal panic is caught and returned as SSR_ERR_INTERNAL. Out-parameters are written
 * only on success (on failure *out is set to NULL).
 *
 * Threads: an SsrEngine may be used from several threads at once (e.g. ssr_session_new on many
 * threads). An SsrSession must be used from one thread at a time (it may move between threads).
 * A session keeps what it needs of its engine alive: engine and sessions may be freed in any order.
 *
 * Environment (read by ssr_engine_new, as the ssr-gpu command line reads it): SSR_GPU_BACKEND and
 * SSR_GPU_ADAPTER pick the adapter, SSR_GPU_CACHE_DIR (else $XDG_CACHE_HOME/ssr-gpu, else
 * ~/.cache/ssr-gpu) holds the pipeline cache, SSR_GPU_AUTOTUNE=off|cached|force picks the kernel
 * tiles (default off). Same weights, frames and environment give the same trajectories as
 * `ssr-gpu infer --tensors`, bit for bit.
 *
 * File formats and the meaning of every input are in the specification, io.md.
 */
#ifndef SSR_GPU_H
#define SSR_GPU_H

#ifdef __cplusplus
extern "C" {
#endif

/* Return codes. */
#define SSR_OK 0
/* A NULL or misaligned pointer, a string that is not UTF-8, a command outside 0..2, an unknown
 * precision string. */
#define SSR_ERR_INVALID_ARGUMENT 1
/* The frame's values are invalid (NaN or infinite); nothing was run, the session is unchanged. */
#define SSR_ERR_INVALID_INPUT 2
/* No usable GPU adapter, a missing feature or limit, a device error, out of memory, or a lost
 * device (then free the engine and its sessions and create new ones). */
#define SSR_ERR_DEVICE 3
/* The weights file is missing, unreadable or not the model's (or another file error). */
#define SSR_ERR_WEIGHTS_IO 4
/* A bug in ssr-gpu (internal error or caught panic); please report the message. */
#define SSR_ERR_INTERNAL 5
/* The GPU produced NaN or infinite outputs: the frame was rejected and the session's history
 * dropped; the session can run the next frame. */
#define SSR_ERR_NON_FINITE_OUTPUT 6

/* Device, pipelines and weights; shared by all its sessions. */
typedef struct SsrEngine SsrEngine;
/* One temporal stream of frames (its own previous BEV and scene bookkeeping). */
typedef struct SsrSession SsrSession;

/*
 * Open the weights file weights_path (safetensors, io.md section 1; checked strictly) and build
 * an engine in *out. precision: "f32", "f16" (needs a GPU with SHADER_F16) or NULL (= "f32");
 * any other string is SSR_ERR_INVALID_ARGUMENT. Takes seconds (device start, weight upload).
 * Returns 0, or nonzero with *out = NULL.
 */
int ssr_engine_new(const char *weights_path, const char *precision, SsrEngine **out);

/* Free an engine. NULL is a no-op. Its sessions stay usable until they are freed. */
void ssr_engine_free(SsrEngine *engine);

/*
 * A new session on engine in *out, starting without history. Many sessions per engine, each used
 * by one thread at a time. Returns 0, or nonzero with *out = NULL.
 */
int ssr_session_new(const SsrEngine *engine, SsrSession **out);

/* Free a session. NULL is a no-op. */
void ssr_session_free(SsrSession *session);

/*
 * Run one frame (io.md section 2) through session and write its plan.
 *   img          6*3*384*640 floats: [camera][channel][row][column], normalised, resized, padded
 *   lidar2img    6*4*4 doubles: per camera a row-major 4x4 for the resized image
 *   can_bus      18 doubles, absolute (the session computes the deltas to the previous frame)
 *   command      0 turn right, 1 turn left, 2 go straight; anything else is an error
 *   scene_token  the frame's scene; a token other than the previous frame's starts a new scene
 *                (the history is reset). NULL: continues the current scene.
 *   trajectory   out: 6*2 floats, the selected plan: per step (x, y) in metres, cumulative
 *   trajectories out: 3*6*2 floats, all three modes in command order; or NULL
 * The inputs are only read during the call; the outputs are written only on success. The whole
 * model runs in one GPU submit; the call returns when its outputs are back.
 * Returns 0 or nonzero (NaN in img, for example, is SSR_ERR_INVALID_INPUT).
 */
int ssr_session_run(SsrSession *session,
                    const float *img,
                    const double *lidar2img,
                    const double *can_bus,
                    int command,
                    const char *scene_token,
                    float *trajectory,
                    float *trajectories);

/*
 * What the last call of this library on this thread said: the error message after a failure, ""
 * after a success (or before any call). Never NULL; valid until the next call on this thread.
 */
const char *ssr_last_error(void);

/* The library version, e.g. "0.1.0" (a static string). */
const char *ssr_version(void);

#ifdef __cplusplus
}
#endif

#endif /* SSR_GPU_H */

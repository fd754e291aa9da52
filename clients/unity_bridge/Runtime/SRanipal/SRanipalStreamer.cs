// Streams the Vive Pro Eye's eye and lip tracking (HTC SRanipal SDK) to sean-together: the 73
// facial features of every `face` frame, in protocol order, and the combined gaze direction in
// the map frame (`gaze`). Frames carry the SDK's own capture timestamps, mapped to the client
// clock (SdkClockMapper), not the time Unity happened to read them.
//
// Compiled only with the scripting define SEAN_TOGETHER_SRANIPAL (this folder's asmdef also has
// it as a define constraint), so the package builds in projects without the SDK. The SDK must be
// in an assembly named ViveSR (see the package README).
#if SEAN_TOGETHER_SRANIPAL
using System;
using System.Runtime.InteropServices;
using SeanTogether.Protocol;
using UnityEngine;
using ViveSR;
using ViveSR.anipal.Eye;
using ViveSR.anipal.Lip;

namespace SeanTogether.Unity
{
    [AddComponentMenu("sean-together/SRanipal Streamer")]
    public sealed class SRanipalStreamer : MonoBehaviour
    {
        [SerializeField] private SeanTogetherSession session;
        [Tooltip("The HMD camera: turns the headset-relative gaze into the map frame.")]
        [SerializeField] private Transform head;
        [Tooltip("Face frames per second at most (lip tracking runs at about 60 Hz).")]
        [SerializeField] private float faceRateHz = 60f;
        [Tooltip("LipShape_v2 shapes the SDK provides: 37, or 33 with an older SDK (the rest are sent as 0).")]
        [SerializeField] private int lipShapeCount = 37;
        [SerializeField] private bool streamWhilePaused = false;

        private EyeData_v2 _eye = new EyeData_v2();
        private LipData_v2 _lip = new LipData_v2();
        private readonly float[] _lipWeights = new float[60];
        private readonly SdkClockMapper _eyeClock = new SdkClockMapper(1000000L);
        private readonly SdkClockMapper _lipClock = new SdkClockMapper(1000000L);
        private int _lastEyeFrame = int.MinValue, _lastLipFrame = int.MinValue;
        private float _lastFaceAt = float.NegativeInfinity;
        private bool _warnedEye, _warnedLip;

        // The lip camera's image, 8-bit grey: GetLipData_v2 copies it into `image`, so the buffer
        // must exist before the first call (the SDK's own SRanipal_Lip_v2 allocates it the same
        // way); a null pointer makes the native side write through it.
        private const int LipImageWidth = 800, LipImageHeight = 400;
        private bool _eyeV2, _lipV2;

        private void Awake()
        {
            // The SDK marshals into these; they must exist before the first call.
            _lip.prediction_data.blend_shape_weight = new float[60];
            _lip.image = Marshal.AllocCoTaskMem(LipImageWidth * LipImageHeight);
        }

        private void OnDestroy()
        {
            if (_lip.image != IntPtr.Zero)
            {
                Marshal.FreeCoTaskMem(_lip.image);
                _lip.image = IntPtr.Zero;
            }
        }

        private void Start()
        {
            // The *_v2 calls need the frameworks set to version 2 (the Vive Pro Eye's eye data v2,
            // LipShape_v2): with version 1 they fail or fill nothing. Say so once, and skip them.
            SRanipal_Eye_Framework eye = SRanipal_Eye_Framework.Instance;
            SRanipal_Lip_Framework lip = SRanipal_Lip_Framework.Instance;
            _eyeV2 = eye != null && eye.EnableEyeVersion == SRanipal_Eye_Framework.SupportedEyeVersion.version2;
            _lipV2 = lip != null && lip.EnableLipVersion == SRanipal_Lip_Framework.SupportedLipVersion.version2;
            if (!_eyeV2)
                Debug.LogError(eye == null
                    ? "sean-together: no SRanipal Eye Framework in the scene: no gaze and no eye features"
                    : "sean-together: set the SRanipal Eye Framework's Enable Eye Version to version 2 (it is " +
                      eye.EnableEyeVersion + "): no gaze and no eye features until then");
            if (!_lipV2)
                Debug.LogError(lip == null
                    ? "sean-together: no SRanipal Lip Framework in the scene: no lip features"
                    : "sean-together: set the SRanipal Lip Framework's Enable Lip Version to version 2 (it is " +
                      lip.EnableLipVersion + "): no lip features until then");
        }

        // Polled once per rendered frame: the gaze is turned into the map frame with the head's
        // pose, which only the main thread can read. (The SDK's 120 Hz callback runs on its own
        // thread, where Transforms are off limits.)
        private void LateUpdate()
        {
            SessionClient client = session != null ? session.Client : null;
            if (client == null || (session.IsFrozen && !streamWhilePaused)) return;
            long now = client.Clock.NowNs();
            double scale = client.Clock.TimeScale;

            bool eyeNew = false, eyeOk = false;
            if (_eyeV2 && SRanipal_Eye_Framework.Status == SRanipal_Eye_Framework.FrameworkStatus.WORKING)
            {
                eyeOk = SRanipal_Eye_API.GetEyeData_v2(ref _eye) == Error.WORK && !_eye.no_user;
                eyeNew = eyeOk && _eye.frame_sequence != _lastEyeFrame;
            }
            else if (_eyeV2 && !_warnedEye)
            {
                _warnedEye = true;
                Debug.LogWarning("sean-together: SRanipal eye framework is not WORKING (" + SRanipal_Eye_Framework.Status + ")");
            }
            bool lipNew = false, lipOk = false;
            if (_lipV2 && SRanipal_Lip_Framework.Status == SRanipal_Lip_Framework.FrameworkStatus.WORKING)
            {
                lipOk = SRanipal_Lip_API.GetLipData_v2(ref _lip) == Error.WORK;
                lipNew = lipOk && _lip.frame != _lastLipFrame;
            }
            else if (_lipV2 && !_warnedLip)
            {
                _warnedLip = true;
                Debug.LogWarning("sean-together: SRanipal lip framework is not WORKING (" + SRanipal_Lip_Framework.Status + ")");
            }

            if (eyeNew)
            {
                _lastEyeFrame = _eye.frame_sequence;
                long t = _eyeClock.Map(_eye.timestamp, now, scale);
                SingleEyeData combined = _eye.verbose_data.combined.eye_data;
                bool valid = combined.GetValidity(SingleEyeDataValidity.SINGLE_EYE_DATA_GAZE_DIRECTION_VALIDITY);
                Transform h = head != null ? head : (Camera.main != null ? Camera.main.transform : null);
                if (h != null)
                {
                    double yaw, pitch;
                    Vector3 d = combined.gaze_direction_normalized;
                    session.Frame.SdkGazeToMap(d.x, d.y, d.z, UnityMath.ToQuat(h.rotation), out yaw, out pitch);
                    client.Capture("gaze", t, FrameData.Gaze(yaw, pitch, valid));
                }
            }

            if (!(eyeNew || lipNew)) return;
            float unscaled = Time.unscaledTime;
            if (faceRateHz > 0 && unscaled - _lastFaceAt < 0.999f / faceRateHz) return;
            _lastFaceAt = unscaled;
            if (lipNew)
            {
                _lastLipFrame = _lip.frame;
                if (_lip.prediction_data.blend_shape_weight != null)
                    System.Array.Copy(_lip.prediction_data.blend_shape_weight, _lipWeights,
                                      System.Math.Min(_lipWeights.Length, _lip.prediction_data.blend_shape_weight.Length));
            }
            // The frame's time is the newer of the two samples it combines.
            long eyeT = eyeOk ? _eyeClock.Map(_eye.timestamp, now, scale) : long.MinValue;
            long lipT = lipOk ? _lipClock.Map(_lip.time, now, scale) : long.MinValue;
            long faceT = System.Math.Max(eyeT, lipT);
            if (faceT == long.MinValue) faceT = now;

            bool eyeValid, lipValid;
            float[] values = FaceVector.Build(
                eyeOk, Eye(_eye.verbose_data.left), Eye(_eye.verbose_data.right), Eye(_eye.verbose_data.combined.eye_data),
                Expression(_eye.expression_data.left), Expression(_eye.expression_data.right),
                lipOk, _lipWeights, lipShapeCount, out eyeValid, out lipValid);
            client.Capture("face", faceT, FrameData.Face(values, eyeValid, lipValid));
        }

        private static EyeSample Eye(SingleEyeData d)
        {
            return new EyeSample
            {
                GazeOriginX = d.gaze_origin_mm.x, GazeOriginY = d.gaze_origin_mm.y, GazeOriginZ = d.gaze_origin_mm.z,
                GazeDirectionX = d.gaze_direction_normalized.x, GazeDirectionY = d.gaze_direction_normalized.y,
                GazeDirectionZ = d.gaze_direction_normalized.z,
                PupilDiameterMm = d.pupil_diameter_mm,
                Openness = d.eye_openness,
                PupilPositionX = d.pupil_position_in_sensor_area.x, PupilPositionY = d.pupil_position_in_sensor_area.y,
                GazeOriginValid = d.GetValidity(SingleEyeDataValidity.SINGLE_EYE_DATA_GAZE_ORIGIN_VALIDITY),
                GazeDirectionValid = d.GetValidity(SingleEyeDataValidity.SINGLE_EYE_DATA_GAZE_DIRECTION_VALIDITY),
                PupilDiameterValid = d.GetValidity(SingleEyeDataValidity.SINGLE_EYE_DATA_PUPIL_DIAMETER_VALIDITY),
                OpennessValid = d.GetValidity(SingleEyeDataValidity.SINGLE_EYE_DATA_EYE_OPENNESS_VALIDITY),
                PupilPositionValid = d.GetValidity(SingleEyeDataValidity.SINGLE_EYE_DATA_PUPIL_POSITION_IN_SENSOR_AREA_VALIDITY),
            };
        }

        private static EyeExpressionSample Expression(SingleEyeExpression e)
        {
            return new EyeExpressionSample { Wide = e.eye_wide, Squeeze = e.eye_squeeze, Frown = e.eye_frown };
        }
    }
}
#endif

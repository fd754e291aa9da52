// Stand-ins for the HTC SRanipal SDK's C# declarations SRanipalStreamer uses (names, types and
// namespaces as in the SDK's Unity plugin: SRanipal_Eye_API, SRanipal_EyeDataType_v2,
// SRanipal_LipData_v2, the framework components and ViveSR.Error), so CI compiles the streamer
// with SEAN_TOGETHER_SRANIPAL defined. Compile-only: no eye tracker here.
using System;
using System.Runtime.InteropServices;
using UnityEngine;

namespace ViveSR
{
    public enum Error : int
    {
        RUNTIME_NOT_FOUND = -3,
        NOT_INITIAL = -2,
        FAILED = -1,
        WORK = 0,
    }
}

namespace ViveSR.anipal.Eye
{
    public enum SingleEyeDataValidity : int
    {
        SINGLE_EYE_DATA_GAZE_ORIGIN_VALIDITY,
        SINGLE_EYE_DATA_GAZE_DIRECTION_VALIDITY,
        SINGLE_EYE_DATA_PUPIL_DIAMETER_VALIDITY,
        SINGLE_EYE_DATA_EYE_OPENNESS_VALIDITY,
        SINGLE_EYE_DATA_PUPIL_POSITION_IN_SENSOR_AREA_VALIDITY,
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct SingleEyeData
    {
        public ulong eye_data_validata_bit_mask;
        public Vector3 gaze_origin_mm;
        public Vector3 gaze_direction_normalized;
        public float pupil_diameter_mm;
        public float eye_openness;
        public Vector2 pupil_position_in_sensor_area;

        public bool GetValidity(SingleEyeDataValidity validity)
        {
            return (eye_data_validata_bit_mask & (ulong)(1 << (int)validity)) > 0;
        }
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct CombinedEyeData
    {
        public SingleEyeData eye_data;
        [MarshalAs(UnmanagedType.I1)] public bool convergence_distance_validity;
        public float convergence_distance_mm;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct VerboseData
    {
        public SingleEyeData left;
        public SingleEyeData right;
        public CombinedEyeData combined;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct SingleEyeExpression
    {
        public float eye_wide;
        public float eye_squeeze;
        public float eye_frown;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct EyeExpression
    {
        public SingleEyeExpression left;
        public SingleEyeExpression right;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct EyeData_v2
    {
        public bool no_user;
        public int frame_sequence;
        public int timestamp; // ms
        public VerboseData verbose_data;
        public EyeExpression expression_data;
    }

    public static class SRanipal_Eye_API
    {
        public static Error GetEyeData_v2(ref EyeData_v2 data) { throw new NotSupportedException("stand-in: compile only"); }
    }

    public class SRanipal_Eye_Framework : MonoBehaviour
    {
        public enum FrameworkStatus { STOP, START, WORKING, ERROR, NOT_SUPPORT }
        public enum SupportedEyeVersion { version1, version2 }
        public static FrameworkStatus Status { get; protected set; }
        public static SRanipal_Eye_Framework Instance { get { return null; } }
        public SupportedEyeVersion EnableEyeVersion = SupportedEyeVersion.version1;
    }
}

namespace ViveSR.anipal.Lip
{
    [StructLayout(LayoutKind.Sequential)]
    public struct PredictionData_v2
    {
        [MarshalAs(UnmanagedType.ByValArray, SizeConst = 60)]
        public float[] blend_shape_weight;
    }

    [StructLayout(LayoutKind.Sequential)]
    public struct LipData_v2
    {
        public int frame;
        public int time; // ms
        public IntPtr image;
        public PredictionData_v2 prediction_data;
    }

    public static class SRanipal_Lip_API
    {
        public static Error GetLipData_v2(ref LipData_v2 data) { throw new NotSupportedException("stand-in: compile only"); }
    }

    public class SRanipal_Lip_Framework : MonoBehaviour
    {
        public enum FrameworkStatus { STOP, START, WORKING, ERROR }
        public enum SupportedLipVersion { version1, version2 }
        public static FrameworkStatus Status { get; protected set; }
        public static SRanipal_Lip_Framework Instance { get { return null; } }
        public SupportedLipVersion EnableLipVersion = SupportedLipVersion.version1;
    }
}

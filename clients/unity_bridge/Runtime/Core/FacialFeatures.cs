// The 73 facial features of a `face` frame (SRanipal SDK, Vive Pro Eye) in their fixed order:
// protocol/features.py and `facial_features` in docs/wire-schema.json.
using System;

namespace SeanTogether.Protocol
{
    public static class FacialFeatures
    {
        public const int EyeCount = 36;
        public const int LipCount = 37; // the SDK's LipShape_v2 enum, indices 0-36
        public const int Count = EyeCount + LipCount;

        public static readonly string[] Names =
        {
            "gaze_origin_mm_left_x", "gaze_origin_mm_left_y", "gaze_origin_mm_left_z",
            "gaze_origin_mm_right_x", "gaze_origin_mm_right_y", "gaze_origin_mm_right_z",
            "gaze_direction_normalized_left_x", "gaze_direction_normalized_left_y", "gaze_direction_normalized_left_z",
            "gaze_direction_normalized_right_x", "gaze_direction_normalized_right_y", "gaze_direction_normalized_right_z",
            "pupil_diameter_mm_left", "pupil_diameter_mm_right",
            "eye_openness_left", "eye_openness_right",
            "pupil_position_in_sensor_area_left_x", "pupil_position_in_sensor_area_left_y",
            "pupil_position_in_sensor_area_right_x", "pupil_position_in_sensor_area_right_y",
            "gaze_origin_mm_combined_x", "gaze_origin_mm_combined_y", "gaze_origin_mm_combined_z",
            "gaze_direction_normalized_combined_x", "gaze_direction_normalized_combined_y", "gaze_direction_normalized_combined_z",
            "pupil_diameter_mm_combined", "eye_openness_combined",
            "pupil_position_in_sensor_area_combined_x", "pupil_position_in_sensor_area_combined_y",
            "eye_wide_left", "eye_wide_right", "eye_squeeze_left", "eye_squeeze_right", "eye_frown_left", "eye_frown_right",
            "jaw_right", "jaw_left", "jaw_forward", "jaw_open", "mouth_ape_shape", "mouth_upper_right",
            "mouth_upper_left", "mouth_lower_right", "mouth_lower_left", "mouth_upper_overturn",
            "mouth_lower_overturn", "mouth_pout", "mouth_smile_right", "mouth_smile_left",
            "mouth_sad_right", "mouth_sad_left", "cheek_puff_right", "cheek_puff_left", "cheek_suck",
            "mouth_upper_upright", "mouth_upper_upleft", "mouth_lower_downright", "mouth_lower_downleft",
            "mouth_upper_inside", "mouth_lower_inside", "mouth_lower_overlay", "tongue_longstep1",
            "tongue_left", "tongue_right", "tongue_up", "tongue_down", "tongue_roll", "tongue_longstep2",
            "tongue_upright_morph", "tongue_upleft_morph", "tongue_downright_morph", "tongue_downleft_morph",
        };

        public static int IndexOf(string name)
        {
            int i = Array.IndexOf(Names, name);
            if (i < 0) throw new ArgumentException("no facial feature '" + name + "'", "name");
            return i;
        }
    }

    /// <summary>One eye's SRanipal verbose data, as the SDK gives it (its right-handed frame,
    /// millimetres, 0..1 for openness and pupil position). The SDK fills invalid fields too; the
    /// flags say which ones it vouches for.</summary>
    public struct EyeSample
    {
        public float GazeOriginX, GazeOriginY, GazeOriginZ;
        public float GazeDirectionX, GazeDirectionY, GazeDirectionZ;
        public float PupilDiameterMm;
        public float Openness;
        public float PupilPositionX, PupilPositionY;
        public bool GazeOriginValid, GazeDirectionValid, PupilDiameterValid, OpennessValid, PupilPositionValid;
    }

    public struct EyeExpressionSample
    {
        public float Wide, Squeeze, Frown;
    }

    /// <summary>Puts SRanipal samples into the 73-value order. Eye validity: the SDK delivered a
    /// sample with a user present and both eyes' openness flagged valid (openness stays
    /// meaningful through a blink; the gaze ray's validity travels on the `gaze` stream). Lip
    /// validity: the SDK delivered lip weights. A non-finite value (never seen from the SDK, but
    /// JSON cannot carry it) becomes 0 and marks its group invalid.</summary>
    public static class FaceVector
    {
        public static float[] Build(bool eyeDelivered, EyeSample left, EyeSample right, EyeSample combined,
                                    EyeExpressionSample leftExpression, EyeExpressionSample rightExpression,
                                    bool lipDelivered, float[] lipWeights, int lipShapeCount,
                                    out bool eyeValid, out bool lipValid)
        {
            var v = new float[FacialFeatures.Count];
            int i = 0;
            if (eyeDelivered)
            {
                PutXyz(v, ref i, left.GazeOriginX, left.GazeOriginY, left.GazeOriginZ);
                PutXyz(v, ref i, right.GazeOriginX, right.GazeOriginY, right.GazeOriginZ);
                PutXyz(v, ref i, left.GazeDirectionX, left.GazeDirectionY, left.GazeDirectionZ);
                PutXyz(v, ref i, right.GazeDirectionX, right.GazeDirectionY, right.GazeDirectionZ);
                v[i++] = left.PupilDiameterMm; v[i++] = right.PupilDiameterMm;
                v[i++] = left.Openness; v[i++] = right.Openness;
                v[i++] = left.PupilPositionX; v[i++] = left.PupilPositionY;
                v[i++] = right.PupilPositionX; v[i++] = right.PupilPositionY;
                PutXyz(v, ref i, combined.GazeOriginX, combined.GazeOriginY, combined.GazeOriginZ);
                PutXyz(v, ref i, combined.GazeDirectionX, combined.GazeDirectionY, combined.GazeDirectionZ);
                v[i++] = combined.PupilDiameterMm; v[i++] = combined.Openness;
                v[i++] = combined.PupilPositionX; v[i++] = combined.PupilPositionY;
                v[i++] = leftExpression.Wide; v[i++] = rightExpression.Wide;
                v[i++] = leftExpression.Squeeze; v[i++] = rightExpression.Squeeze;
                v[i++] = leftExpression.Frown; v[i++] = rightExpression.Frown;
            }
            eyeValid = eyeDelivered && left.OpennessValid && right.OpennessValid;
            if (!Sanitize(v, 0, FacialFeatures.EyeCount)) eyeValid = false;

            lipValid = false;
            if (lipDelivered && lipWeights != null)
            {
                // An older SDK stops at 33 shapes: the rest stay 0 (the frame still says lip_valid).
                int n = Math.Min(Math.Min(lipShapeCount, FacialFeatures.LipCount), lipWeights.Length);
                Array.Copy(lipWeights, 0, v, FacialFeatures.EyeCount, n);
                lipValid = n > 0;
            }
            if (!Sanitize(v, FacialFeatures.EyeCount, FacialFeatures.LipCount)) lipValid = false;
            return v;
        }

        private static void PutXyz(float[] v, ref int i, float x, float y, float z)
        {
            v[i++] = x; v[i++] = y; v[i++] = z;
        }

        private static bool Sanitize(float[] v, int start, int count)
        {
            bool clean = true;
            for (int k = start; k < start + count; k++)
            {
                if (float.IsNaN(v[k]) || float.IsInfinity(v[k])) { v[k] = 0f; clean = false; }
            }
            return clean;
        }
    }
}

# One garment of an avatar: its rest-state mesh in the avatar's canonical pose and
# its cloth material (StVK membrane + dihedral bending, HOOD parameterisation).

string name                # unique within the avatar, e.g. "tshirt"
string garment_type        # tshirt, longsleeve, tank, pants, shorts, skirt, dress
uint8 layer                # 0 = closest to the body; outer garments have larger layers
TriangleMesh mesh          # rest state, canonical pose, skinned to the avatar skeleton
string material_preset     # jersey, cotton, denim, silk or custom
float32 density            # kg / m^2 (area density)
float32 lame_mu            # Pa, StVK shear modulus
float32 lame_lambda        # Pa, StVK first Lame parameter
float32 bending_stiffness  # N m, dihedral bending coefficient
float32 thickness          # m

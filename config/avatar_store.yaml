# Node `avatar_store`: publishes a saved avatar latched on `avatar`, and/or saves each
# new avatar id/version seen on `avatar` as <avatar_id>_v<version>.npz.
/**:
  ros__parameters:
    # Saved avatar file (.npz, cha_core.avatar.save_avatar) to publish at start; '' = none.
    load: ""
    # Folder for saving new avatars from `avatar`; '' = do not save.
    save_dir: ""
    # frame_id of the published AvatarModel (its canonical frame).
    frame_id: canonical
